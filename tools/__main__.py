"""``python -m platoon.tools`` is the ``platoon`` command."""

import sys

from platoon.tools.cli import main

sys.exit(main())
