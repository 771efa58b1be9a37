"""Link faults as seeded transforms of a message stream (model/faults.py), their validation,
and their effect on the in-process simulation."""

from __future__ import annotations

import numpy as np
import pytest
from platoon.model.faults import (
    Faults,
    LinkFault,
    LinkReceiver,
    ReceiverPolicy,
    faults_from_dict,
    load_faults,
)
from platoon.model.scenario import ScenarioError, load_scenario
from platoon.tools.metrics import compute_metrics
from platoon.tools.simulation import run

DT = 0.01


def stream(rule: LinkFault, n: int = 4000, seed: int = 1, base_delay: int = 1):
    """Run n messages through one link; return (accepted (tick, source) pairs, receiver)."""
    rx = LinkReceiver(link="vnf/3", rules=(rule,), seed=seed, base_delay=base_delay)
    accepted = []
    for k in range(n + 30):
        if k < n:
            rx = rx.send(k, DT)
        rx, got, _ = rx.release(k)
        accepted += [(k, src) for src in got]
    return accepted, rx


def test_ideal_link_delivers_every_message_after_the_base_delay():
    accepted, rx = stream(LinkFault(start=1e9))  # rule never active: ideal
    assert [src for _, src in accepted] == list(range(4000))
    assert all(k - src == 1 for k, src in accepted)
    assert rx.refused == (0, 0, 0)


def test_bernoulli_loss_rate_and_reproducibility():
    accepted, _ = stream(LinkFault(loss=0.2))
    assert 0.77 < len(accepted) / 4000 < 0.83
    again, _ = stream(LinkFault(loss=0.2))
    other, _ = stream(LinkFault(loss=0.2), seed=2)
    assert accepted == again and accepted != other


def test_gilbert_elliott_loss_comes_in_bursts():
    rule = LinkFault(ge_good_to_bad=0.02, ge_bad_to_good=0.2, ge_loss_bad=1.0)
    accepted, _ = stream(rule, n=20000)
    got = np.zeros(20000, bool)
    got[[src for _, src in accepted]] = True
    lost = ~got
    # mean burst length 1 / p(bad -> good) = 5, stationary loss 0.02 / 0.22 = 9 %
    edges = np.flatnonzero(np.diff(lost.astype(int)) == 1)
    bursts = lost.sum() / max(len(edges), 1)
    assert 3.5 < bursts < 7 and 0.06 < lost.mean() < 0.13
    # a Bernoulli channel with the same loss has bursts near 1 / (1 - p) = 1.1
    b, _ = stream(LinkFault(loss=lost.mean()), n=20000)
    got_b = np.zeros(20000, bool)
    got_b[[src for _, src in b]] = True
    edges_b = np.flatnonzero(np.diff((~got_b).astype(int)) == 1)
    assert (~got_b).sum() / len(edges_b) < 1.5


def test_delay_and_jitter():
    accepted, _ = stream(LinkFault(delay_ticks=3, jitter_ticks=2))
    ages = np.array([k - src for k, src in accepted])
    assert ages.min() >= 4 and ages.max() <= 6  # base 1 + 3 + 0..2
    assert len(set(ages.tolist())) == 3


def test_reorder_and_duplicates_are_refused_by_the_receiver():
    _, rx = stream(LinkFault(reorder=0.3))
    assert rx.refused[2] > 500  # out-of-order: the held-back message arrives after its successor
    _, rx = stream(LinkFault(duplicate=0.25))
    assert 800 < rx.refused[1] < 1200
    _, rx = stream(LinkFault(corrupt=0.1))
    assert 300 < rx.refused[0] < 500


def test_freeze_keeps_delivering_the_same_old_message():
    accepted, rx = stream(LinkFault(freeze_from=10.0, freeze_until=20.0))
    held = [src for k, src in accepted if 1000 < k <= 2000]
    assert held == [1000]  # the message of the first frozen tick, then nothing new
    assert rx.refused[1] >= 999  # the frozen copies are refused as duplicates
    after = [src for k, src in accepted if k > 2001]
    assert after[0] >= 2000


def test_faults_file_validation_names_the_key(tmp_path):
    with pytest.raises(ScenarioError, match=r"link\[0\]\.loss"):
        faults_from_dict({"link": [{"loss": 1.5}]})
    with pytest.raises(ScenarioError, match=r"link\[0\]\.delai_ticks.*delay_ticks"):
        faults_from_dict({"link": [{"delai_ticks": 1}]})
    with pytest.raises(ScenarioError, match=r"process\[0\]\.target"):
        faults_from_dict({"process": [{"kind": "kill", "target": "agent/x", "at": 1.0}]})
    with pytest.raises(ScenarioError, match=r"receiver\.policy"):
        faults_from_dict({"receiver": {"policy": "guess"}})
    path = tmp_path / "f.toml"
    path.write_text('seed = 4\n[[link]]\nlinks = "vnf/12"\nloss = 0.5\n')
    f = load_faults(path)
    assert f.seed == 4 and f.for_link("vnf/12") and not f.for_link("vnf/11")


def test_faults_on_a_zero_delay_chain_are_refused():
    sc = load_scenario("paper", ["n_uavs=3", "duration=0.1"])
    with pytest.raises(ScenarioError, match="information.pattern"):
        run(sc, faults=Faults(links=(LinkFault(loss=0.1),)))


def paper_with(faults: Faults):
    sc = load_scenario("paper", ["information.pattern=previous-tick"])
    result = run(sc, record=False, faults=faults)
    return compute_metrics(result.stats, duration=sc.duration, wall_s=result.wall_s), result


@pytest.mark.slow
@pytest.mark.parallel
def test_paper_delay_and_loss_hold_bounded_propagate_better():
    """2 ticks of delay and 20 % loss on every VNF link (issue 5)."""
    rule = (LinkFault(links="vnf/*", delay_ticks=2, loss=0.2),)
    hold, _ = paper_with(Faults(seed=3, links=rule, receiver=ReceiverPolicy(policy="hold")))
    prop, _ = paper_with(Faults(seed=3, links=rule, receiver=ReceiverPolicy(policy="propagate")))
    assert not hold["diverged"] and not prop["diverged"]
    assert hold["final"]["h_max"] < 2.0 and hold["final"]["e_max"] < 1e-2
    assert prop["final"]["h_max"] * 5 <= hold["final"]["h_max"]


@pytest.mark.slow
@pytest.mark.parallel
def test_staleness_limit_sends_followers_to_safe_flight_and_back():
    """A VNF link frozen for 3 s: its follower flies level, then rejoins when data returns."""
    sc = load_scenario(
        "paper",
        [
            "information.pattern=previous-tick",
            "information.predictor=true",
            "n_uavs=4",
            "duration=25",
            "operator.segments=[]",
        ],
    )
    faults = Faults(
        links=(LinkFault(links="vnf/2", freeze_from=5.0, freeze_until=8.0),),
        receiver=ReceiverPolicy(policy="propagate", staleness_ticks=50),
    )
    result = run(sc, faults=faults)
    c = result.final.counters
    assert 230 < c.safe_flight_ticks < 260  # 3 s minus the 0.5 s staleness limit, one follower
    m = compute_metrics(result.stats, duration=sc.duration, wall_s=result.wall_s)
    assert not m["diverged"] and m["final"]["h_max"] < 1e-2


def test_a_blown_up_run_is_reported_as_diverged_not_raised():
    """Propagating over 10 ticks of delay with loss destabilises the platoon (docs/CONVENTIONS.md):
    the run stops and reports divergence instead of failing inside the controller's SVD."""
    sc = load_scenario("paper", ["information.pattern=previous-tick", "duration=4"])
    faults = Faults(
        links=(LinkFault(links="vnf/*", delay_ticks=10, loss=0.1),),
        receiver=ReceiverPolicy(policy="propagate"),
    )
    result = run(sc, record=False, faults=faults)
    m = compute_metrics(result.stats, duration=sc.duration, wall_s=result.wall_s)
    assert m["diverged"] and m["diverged_at_s"] < 3.0
