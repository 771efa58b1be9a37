"""The key-expression scheme: where every message of a run lives on the bus.

Every key of a run sits under the run-scoped prefix ``platoon/<run>``, so two runs sharing a
router never see each other's traffic::

    platoon/<run>/uav/<j>/state    UavStateMsg   world   -> agent j
    platoon/<run>/uav/<j>/cmd      UavCmdMsg     agent j -> world
    platoon/<run>/vnf/<j>          VnfMsg        agent j -> agent j+1 (and the monitor); a
                                   batch of them (common.wire.encode_batch)
    platoon/<run>/leader/cmd       LeaderCmdMsg  leader  -> agent 1
    platoon/<run>/events           EventMsg      anyone  -> monitor (faults, misses, restarts)
    platoon/<run>/alive/<role>     liveliness token of a process; <role> is ``agent/<j>``,
                                   ``world``, ``leader``, ``monitor``, ``supervisor``, ...
    platoon/<run>/alive/agent/*    every agent's token (``alive/**``: every token)
    platoon/<run>/**               everything of the run (monitor, recorder)

``j`` is the UAV / VNF index, 1-based (1 is the platoon's head). A run id is one key chunk of
``[A-Za-z0-9_-]+``: no wildcard (``*``), no ``$``, ``/``, ``#`` or ``?``, so a run id can never
widen a subscription. Every function returns a plain ``str``; bad arguments raise ``ValueError``
with the offending value. :func:`parse` is the inverse of the constructors.
"""

from __future__ import annotations

import re

PREFIX = "platoon"

_CHUNK = re.compile(r"[A-Za-z0-9_-]+")

# kind names returned by parse()
UAV_STATE = "uav_state"
UAV_CMD = "uav_cmd"
VNF = "vnf"
LEADER_CMD = "leader_cmd"
EVENTS = "events"
ALIVE = "alive"


def check_run(run: str) -> str:
    """The run id itself if it is one chunk of ``[A-Za-z0-9_-]+``, else ValueError."""
    if not isinstance(run, str) or _CHUNK.fullmatch(run) is None:
        raise ValueError(f"run id must match [A-Za-z0-9_-]+ (no * $ / # ?), got {run!r}")
    return run


def check_j(j: int) -> int:
    """The index itself if it is an int >= 1 (bool refused), else ValueError."""
    if isinstance(j, bool) or not isinstance(j, int) or j < 1:
        raise ValueError(f"UAV index j must be an int >= 1, got {j!r}")
    return j


def check_role(role: str) -> str:
    """A role is one or more ``/``-separated chunks of ``[A-Za-z0-9_-]+`` (``agent/7``)."""
    if not isinstance(role, str) or not all(_CHUNK.fullmatch(c) for c in role.split("/")):
        raise ValueError(f"role must be chunks of [A-Za-z0-9_-]+ joined by '/', got {role!r}")
    return role


def run_prefix(run: str) -> str:
    """``platoon/<run>``."""
    return f"{PREFIX}/{check_run(run)}"


def everything(run: str) -> str:
    """``platoon/<run>/**``: every key of the run."""
    return f"{run_prefix(run)}/**"


def uav_state(run: str, j: int) -> str:
    """``platoon/<run>/uav/<j>/state``: UavStateMsg, world -> agent j."""
    return f"{run_prefix(run)}/uav/{check_j(j)}/state"


def uav_cmd(run: str, j: int) -> str:
    """``platoon/<run>/uav/<j>/cmd``: UavCmdMsg, agent j -> world."""
    return f"{run_prefix(run)}/uav/{check_j(j)}/cmd"


def all_uav_states(run: str) -> str:
    """``platoon/<run>/uav/*/state``: the states of every UAV (monitor)."""
    return f"{run_prefix(run)}/uav/*/state"


def all_uav_cmds(run: str) -> str:
    """``platoon/<run>/uav/*/cmd``: the commands of every agent (world)."""
    return f"{run_prefix(run)}/uav/*/cmd"


def vnf(run: str, j: int) -> str:
    """``platoon/<run>/vnf/<j>``: VnfMsg of VNF j, agent j -> agent j+1."""
    return f"{run_prefix(run)}/vnf/{check_j(j)}"


def all_vnfs(run: str) -> str:
    """``platoon/<run>/vnf/*``: every VNF (monitor)."""
    return f"{run_prefix(run)}/vnf/*"


def leader_cmd(run: str) -> str:
    """``platoon/<run>/leader/cmd``: LeaderCmdMsg, leader -> agent 1."""
    return f"{run_prefix(run)}/leader/cmd"


def events(run: str) -> str:
    """``platoon/<run>/events``: EventMsg from any role."""
    return f"{run_prefix(run)}/events"


def agent_role(j: int) -> str:
    """``agent/<j>``: the liveliness role of agent j."""
    return f"agent/{check_j(j)}"


def alive(run: str, role: str) -> str:
    """``platoon/<run>/alive/<role>``: the liveliness token of a process."""
    return f"{run_prefix(run)}/alive/{check_role(role)}"


def all_alive(run: str) -> str:
    """``platoon/<run>/alive/**``: every liveliness token of the run."""
    return f"{run_prefix(run)}/alive/**"


def all_agents_alive(run: str) -> str:
    """``platoon/<run>/alive/agent/*``: the liveliness tokens of every agent."""
    return f"{run_prefix(run)}/alive/agent/*"


def _parse_j(text: str, key: str) -> int:
    if not text.isascii() or not text.isdigit() or text.startswith("0"):
        raise ValueError(f"bad UAV index {text!r} in key {key!r}")
    return int(text)


def split(key: str) -> tuple[str, str, int | None]:
    """``(run, kind, j | None)`` of a concrete key of the scheme, else ValueError.

    For an ``alive`` key, j is the agent index of ``alive/agent/<j>`` and None for other roles.
    """
    if not isinstance(key, str):
        raise ValueError(f"key must be a str, got {key!r}")
    parts = key.split("/")
    if len(parts) < 3 or parts[0] != PREFIX or _CHUNK.fullmatch(parts[1]) is None:
        raise ValueError(f"not a platoon key: {key!r}")
    run, rest = parts[1], parts[2:]
    match rest:
        case ["uav", j, "state"]:
            return run, UAV_STATE, _parse_j(j, key)
        case ["uav", j, "cmd"]:
            return run, UAV_CMD, _parse_j(j, key)
        case ["vnf", j]:
            return run, VNF, _parse_j(j, key)
        case ["leader", "cmd"]:
            return run, LEADER_CMD, None
        case ["events"]:
            return run, EVENTS, None
        case ["alive", "agent", j]:
            return run, ALIVE, _parse_j(j, key)
        case ["alive", *role] if role:
            check_role("/".join(role))
            return run, ALIVE, None
    raise ValueError(f"not a platoon key: {key!r}")


def parse(key: str) -> tuple[str, int | None]:
    """``(kind, j | None)`` of a concrete key (inverse of the constructors), else ValueError.

    kind is one of the kind names above; j is the UAV index for ``uav_state``, ``uav_cmd``, ``vnf``
    and ``alive`` of an agent, None otherwise.
    """
    _, kind, j = split(key)
    return kind, j


def role_of(key: str) -> str:
    """The role of a liveliness key ``platoon/<run>/alive/<role>``, else ValueError."""
    _, kind, _ = split(key)
    if kind != ALIVE:
        raise ValueError(f"not a liveliness key: {key!r}")
    return key.split("/", 3)[3]
