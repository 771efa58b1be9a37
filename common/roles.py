"""What the process roles (world, leader, agent) share besides the command line
(common/command_line.py), refusal accounting (common/refusals.py) and link faults
(common/faulty_bus.py): the stop poll and the key of the world's tick.

Keys used besides common/keys.py:

    platoon/<run>/world/tick   TickMsg   world -> leader (and any observer): tick k has started
    platoon/<run>/world/end    EventMsg  leader or supervisor -> world: end the run at the
                                         current tick (kind ``end-request``; its detail says why)
    platoon/<run>/world/ended  EventMsg  world -> every observer (recorder, supervisor, monitor):
                                         the run has ended (kind ``end``; detail: the world's
                                         JSON summary); only the world may put it, and the
                                         world's end is taken from nowhere else (an ``end`` on
                                         the events key, which every role may put, is refused)
    platoon/<run>/recorder/verdict
                               EventMsg  recorder -> supervisor: a tick's |h| or |e| is beyond
                                         the limit (kind ``limit``) or a VNF speed is at or
                                         below zero (kind ``vnf-speed``); detail JSON: tick,
                                         uav, quantity (h, e, s), value; judged as the tick is
                                         recorded

The outcomes of a run and their exit statuses (``platoon sim`` and ``platoon run``; named in
both --help texts):

    0  done         every tick flown, nothing diverged (also: the operator ended it, ``q``)
    1  failed       a process of the run failed (router, world, recorder; bad configuration)
    2  usage        the command line was refused
    3  non-finite   a state is not finite
    4  limit        |h| or |e| beyond the divergence limit (tools/metrics.DIVERGENCE_LIMIT_M)
    5  vnf-speed    a VNF speed s at or below zero
    6  lost         an agent lost for good (restarts used up): the platoon split
    7  stopped      the run stopped before its last tick for another reason
  130  user         stopped by the user (Ctrl-C; 143 for SIGTERM)
"""

from __future__ import annotations

from platoon.common import keys

OUTCOME_EXIT = {
    "done": 0,
    "operator": 0,
    "failed": 1,
    "non-finite": 3,
    "limit": 4,
    "vnf-speed": 5,
    "lost": 6,
    "stopped": 7,
    "user": 130,
}
OUTCOME_TEXT = {
    "done": "done",
    "operator": "ended by the operator",
    "failed": "failed",
    "non-finite": "diverged: a state is not finite",
    "limit": "diverged: beyond the limit",
    "vnf-speed": "diverged: a VNF speed at or below zero",
    "lost": "an agent was lost",
    "stopped": "stopped before its last tick",
    "user": "stopped by the user",
}
EXIT_STATUS_HELP = (
    "exit status: 0 done (or ended by the operator), 1 a process failed, 2 bad usage, "
    "3 a state not finite, 4 |h| or |e| beyond the limit, 5 a VNF speed <= 0, 6 an agent lost "
    "(the platoon split), 7 stopped before the last tick, 130 stopped by the user (Ctrl-C)"
)
END_REQUEST = "end-request"  # the EventMsg kind on world_end_key
DIVERGED_EXIT = 3  # an agent's exit status when its closed loop is no longer finite

POLL_S = 0.05  # [s] longest wait between checks of the stop flag


def world_tick_key(run: str) -> str:
    """``platoon/<run>/world/tick``: TickMsg, world -> leader (and observers)."""
    return f"{keys.run_prefix(run)}/world/tick"


def world_end_key(run: str) -> str:
    """``platoon/<run>/world/end``: EventMsg(kind="end-request"), leader or supervisor ->
    world: end the run at the current tick."""
    return f"{keys.run_prefix(run)}/world/end"


def world_ended_key(run: str) -> str:
    """``platoon/<run>/world/ended``: EventMsg(kind="end"), world -> observers: the world's
    end, with its JSON summary (only the world may put it: common/access.py)."""
    return f"{keys.run_prefix(run)}/world/ended"


LIMIT_VERDICT = "limit"  # the recorder's verdict kinds on recorder/verdict (the outcomes'
VNF_SPEED_VERDICT = "vnf-speed"  # names): |h| or |e| beyond the limit; a VNF speed s <= 0


def recorder_verdict_key(run: str) -> str:
    """``platoon/<run>/recorder/verdict``: EventMsg(kind="limit"), recorder -> supervisor: the
    run has passed the divergence limit at a tick (only the recorder may put it)."""
    return f"{keys.run_prefix(run)}/recorder/verdict"
