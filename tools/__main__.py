"""``python -m tools`` is the ``platoon`` command."""

import sys

from tools.cli import main

sys.exit(main())
