"""The links of the in-process simulation: one receiving end per receiver, in lockstep.

Each family of links (the VNF links ``vnf/j``, the commands ``uav/j/cmd``, the measurements
``uav/j/state``, the leader's ``leader/cmd``) has one receiving end per receiver. A link without
fault rules is ideal: at tick k its receiver holds the message of tick max(k - base_delay, 0).
A link with rules runs the seeded transform of model/faults.py, exactly as the distributed
runtime's faulty bus does (common/faulty_bus.py), so a faulty run is the same in both.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

from platoon.model.faults import Faults, LinkReceiver


@dataclass(frozen=True, slots=True, kw_only=True)
class Links:
    """Receiving ends of one family of links; ``latest[i]`` is the source tick receiver i holds."""

    names: tuple[str, ...]
    base_delay: int
    receivers: tuple[LinkReceiver | None, ...]  # None: an ideal link
    latest: tuple[int, ...]
    faulty: bool  # some link has fault rules


def make_links(names: tuple[str, ...], base_delay: int, faults: Faults) -> Links:
    rules = [faults.for_link(name) for name in names]
    receivers = tuple(
        LinkReceiver(link=name, rules=r, seed=faults.seed, base_delay=base_delay) if r else None
        for name, r in zip(names, rules, strict=True)
    )
    return Links(
        names=names,
        base_delay=base_delay,
        receivers=receivers,
        latest=(0,) * len(names),
        faulty=any(rules),
    )


def advance(links: Links, tick: int, dt: float) -> tuple[Links, list[tuple[str, str, int]]]:
    """Every sender published its message of ``tick``; deliver what is due at ``tick``.

    Returns the links and the refusals (link, reason, source tick) of this tick."""
    ideal = max(tick - links.base_delay, 0)
    if not links.faulty:
        if links.latest and links.latest[0] == ideal:  # (before the delay has elapsed)
            return links, []
        return Links(  # the constructor, not dataclasses.replace: this runs 4 times a tick
            names=links.names, base_delay=links.base_delay, receivers=links.receivers,
            latest=(ideal,) * len(links.names), faulty=False,
        ), []  # fmt: skip
    receivers: list[LinkReceiver | None] = []
    latest: list[int] = []
    refusals: list[tuple[str, str, int]] = []
    for rx in links.receivers:
        if rx is None:
            receivers.append(None)
            latest.append(ideal)
            continue
        rx, _, refused = rx.send(tick, dt).release(tick)
        receivers.append(rx)
        latest.append(rx.holding)
        refusals.extend((rx.link, reason, src) for reason, src in refused)
    return replace(links, receivers=tuple(receivers), latest=tuple(latest)), refusals


def oldest_needed(links: Links) -> int:
    """The oldest source tick any receiver of the family may still need."""
    ticks = list(links.latest)
    ticks += [rx.oldest_needed() for rx in links.receivers if rx is not None]
    return min(ticks) if ticks else 0
