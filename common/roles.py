"""What the process roles (world, leader, agent) share besides the command line
(common/command_line.py), refusal accounting (common/refusals.py) and link faults
(common/faulty_bus.py): the stop poll and the key of the world's tick.

Keys used besides common/keys.py:

    platoon/<run>/world/tick   TickMsg   world -> leader (and any observer): tick k has started
"""

from __future__ import annotations

from platoon.common import keys

POLL_S = 0.05  # [s] longest wait between checks of the stop flag


def world_tick_key(run: str) -> str:
    """``platoon/<run>/world/tick``: TickMsg, world -> leader (and observers)."""
    return f"{keys.run_prefix(run)}/world/tick"
