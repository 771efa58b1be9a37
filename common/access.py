"""Least privilege on the router: who may do what on which keys of a run, as a Zenoh
``access_control`` section that denies everything not granted.

One user per role instance of a run (:func:`role_user`); each gets a :class:`Grant`, the key
expressions of everything it may do (:func:`grants`), all inside ``platoon/<run>/``, so no user of
one run can touch another run's keys on a router the runs share:

    role        puts                              subscribes to              other
    agent j     uav/<j>/cmd, vnf/<j>, events      uav/<j>/state, pred key    token alive/agent/<j>;
                                                                             gets on vnf/<j>, pred
    world       uav/*/state, world/tick,          uav/*/cmd, world/end       token; alive/** watch
                world/ended, events
    leader      leader/cmd, events                world/tick, vnf/*,         token; alive/** watch
                                                  uav/*/state, events
    recorder    events, recorder/verdict,         platoon/<run>/**           queryable on the run
                cache replies
    monitor     events                            platoon/<run>/**           token; alive/** watch
    supervisor  events, world/end                 platoon/<run>/**           token; alive/** watch
                                                  (the recorder's replay)

where "pred key" is agent j's predecessor's key (``vnf/<j-1>``, agent 1: ``leader/cmd``) and a
role's token is ``alive/<role>``. :func:`acl_rules` turns a grant into Zenoh rules per message
and direction as the router sees them: a put the user sends is ``ingress`` ``put``, a sample the
router delivers to a subscriber is ``egress`` ``put``, a ``get`` is ``ingress query`` answered by
``egress reply``, a queryable is asked by ``egress query`` and answers with ``ingress reply``, a
liveliness watcher receives ``egress liveliness_token``. Anything else (another key, another
message kind, a client without a user) is denied by ``default_permission: "deny"``.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import Any

from platoon.common import keys
from platoon.common.roles import recorder_verdict_key as verdict_key
from platoon.common.roles import world_end_key as end_key
from platoon.common.roles import world_ended_key as ended_key
from platoon.common.roles import world_tick_key as tick_key

ROLES = ("world", "leader", "recorder", "monitor", "supervisor")  # besides agent/<j>


@dataclass(frozen=True, slots=True)
class Grant:
    """What one user may do: key expressions per capability (all concrete or with ``*``)."""

    user: str
    run_keys: str  # platoon/<run>/**
    puts: tuple[str, ...] = ()
    subscribes: tuple[str, ...] = ()
    tokens: tuple[str, ...] = ()
    watches: tuple[str, ...] = ()  # liveliness subscribers and liveliness gets
    queries: tuple[str, ...] = ()  # gets (the last-value cache)
    queryables: tuple[str, ...] = ()  # queryables it serves (and the replies it sends)


def role_user(run: str, role: str) -> str:
    """The Zenoh user name of a role instance of a run: ``<role with . for />@<run>``."""
    return f"{keys.check_role(role).replace('/', '.')}@{keys.check_run(run)}"


def predecessor_key(run: str, j: int) -> str:
    """Agent j's predecessor's key: ``leader/cmd`` for agent 1, else ``vnf/<j-1>``."""
    return keys.leader_cmd(run) if keys.check_j(j) == 1 else keys.vnf(run, j - 1)


def agent_grant(run: str, j: int) -> Grant:
    pred = predecessor_key(run, j)
    return Grant(
        user=role_user(run, keys.agent_role(j)),
        run_keys=keys.everything(run),
        puts=(keys.uav_cmd(run, j), keys.vnf(run, j), keys.events(run)),
        subscribes=(keys.uav_state(run, j), pred),
        tokens=(keys.alive(run, keys.agent_role(j)),),
        queries=(keys.vnf(run, j), pred),
    )


def role_grant(run: str, role: str) -> Grant:
    """The grant of a role other than an agent (``ROLES``)."""
    ev, run_keys = keys.events(run), keys.everything(run)
    puts_and_subscribes = {
        "world": (
            (keys.all_uav_states(run), tick_key(run), ended_key(run), ev),
            (keys.all_uav_cmds(run), end_key(run)),
        ),
        # events: the world's pace reports, for the operator station's status line
        "leader": (
            (keys.leader_cmd(run), ev, end_key(run)),
            (tick_key(run), keys.all_vnfs(run), keys.all_uav_states(run), ev),
        ),
        "recorder": ((ev, verdict_key(run)), (run_keys,)),
        "monitor": ((ev,), (run_keys,)),
        # the whole run: the replay it keeps for a restarted recorder (tools/replay.py)
        "supervisor": ((ev, end_key(run)), (run_keys,)),
    }
    if role not in puts_and_subscribes:
        raise ValueError(f"no grant for role {role!r} (one of {', '.join(ROLES)} or agent/<j>)")
    puts, subscribes = puts_and_subscribes[role]
    return Grant(
        user=role_user(run, role),
        run_keys=run_keys,
        puts=puts,
        subscribes=subscribes,
        tokens=(keys.alive(run, role),),
        watches=(keys.all_alive(run),),
        queryables=(run_keys,) if role == "recorder" else (),
    )


def run_roles(n_agents: int) -> list[str]:
    """Every role instance of a run of n agents: ``ROLES`` then ``agent/1`` .. ``agent/n``."""
    if isinstance(n_agents, bool) or not isinstance(n_agents, int) or n_agents < 1:
        raise ValueError(f"a run needs n_agents >= 1, got {n_agents!r}")
    return [*ROLES, *(keys.agent_role(j) for j in range(1, n_agents + 1))]


def grant_for(run: str, role: str) -> Grant:
    """The grant of any role instance (``agent/<j>`` or one of ``ROLES``)."""
    if role.startswith("agent/"):
        return agent_grant(run, int(role.split("/", 1)[1]))
    return role_grant(run, role)


def grants(run: str, n_agents: int) -> list[Grant]:
    """The grants of every role instance of a run of n agents."""
    return [grant_for(run, role) for role in run_roles(n_agents)]


def acl_rules(grant: Grant) -> list[dict[str, Any]]:
    """Zenoh ACL rules (allow) for one grant; ids are ``<user>:<capability>``."""
    rules: list[dict[str, Any]] = []

    def allow(tag: str, messages: list[str], flow: str, kes: Iterable[str]) -> None:
        kes = list(kes)
        if kes:
            rules.append(
                {
                    "id": f"{grant.user}:{tag}",
                    "messages": messages,
                    "flows": [flow],
                    "permission": "allow",
                    "key_exprs": kes,
                }
            )

    allow("put", ["put"], "ingress", grant.puts)
    # A client sends a put only where it knows of a matching subscriber, and a subscriber
    # (uav/*/cmd) is rarely included in a publisher's key (uav/3/cmd): every user may learn the
    # key expressions of its run's subscriptions and queryables (declarations, never data).
    allow("matching", ["declare_subscriber"], "egress", (grant.run_keys,) if grant.puts else ())
    allow("routes", ["declare_queryable"], "egress", (grant.run_keys,) if grant.queries else ())
    allow("subscribe", ["declare_subscriber"], "ingress", grant.subscribes)
    allow("deliver", ["put"], "egress", grant.subscribes)
    allow("token", ["liveliness_token"], "ingress", grant.tokens)
    allow("watch", ["declare_liveliness_subscriber", "liveliness_query"], "ingress", grant.watches)
    allow("watched", ["liveliness_token", "reply"], "egress", grant.watches)
    allow("query", ["query"], "ingress", grant.queries)
    allow("answer", ["reply"], "egress", grant.queries)
    allow("queryable", ["declare_queryable"], "ingress", grant.queryables)
    allow("asked", ["query"], "egress", grant.queryables)
    allow("reply", ["reply"], "ingress", grant.queryables)
    return rules


def access_control(all_grants: Sequence[Grant]) -> dict[str, Any]:
    """The router's ``access_control`` section: deny by default, each user its grant."""
    rules: list[dict[str, Any]] = []
    subjects: list[dict[str, Any]] = []
    policies: list[dict[str, Any]] = []
    for g in all_grants:
        mine = acl_rules(g)
        rules += mine
        subjects.append({"id": g.user, "usernames": [g.user]})
        policies.append({"id": g.user, "rules": [r["id"] for r in mine], "subjects": [g.user]})
    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": rules,
        "subjects": subjects,
        "policies": policies,
    }
