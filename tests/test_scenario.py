"""Scenario loading: shipped files, round trip, every refusal names its key, overrides."""

from __future__ import annotations

import dataclasses
import math
import re
import tomllib
from pathlib import Path

import pytest
from platoon.model.airframe import ESTIMATED_AERO, TRUE_AERO, Airframe
from platoon.model.gains import LocalGains, OperatorScale, VnfGains
from platoon.model.scenario import (
    Scenario,
    ScenarioError,
    Segment,
    apply_overrides,
    dumps_toml,
    load_scenario,
    resolve_scenario_path,
    scenario_to_toml,
    shipped_scenarios,
)

BASE = {"name": '"t"', "n_uavs": "3", "dt": "0.01", "duration": "1.0", "seed": "0"}


def write(tmp_path: Path, extra: str = "", **top: str) -> Path:
    """A minimal scenario file; top-level values are TOML literals (None drops the key)."""
    values = {**BASE, **top}
    text = "".join(f"{k} = {v}\n" for k, v in values.items() if v is not None)
    path = tmp_path / "s.toml"
    path.write_text(text + "\n" + extra, encoding="utf-8")
    return path


def reloaded(s: Scenario, path: Path) -> Scenario:
    """s written to path as its resolved TOML, and loaded again."""
    path.write_text(scenario_to_toml(s), encoding="utf-8")
    return load_scenario(path)


def segment(
    start: str = "0.0", ramp: str = "0.5", u: str | None = "[0.0, 0.0, 0.0]", more: str = ""
) -> str:
    """One [[operator.segments]] table (TOML literals; u None leaves it out)."""
    text = f"[[operator.segments]]\nstart = {start}\nend = 2.0\nramp = {ramp}\n"
    return text + (f"u = {u}\n" if u is not None else "") + more


# ---------------------------------------------------------------------------------------------
# Shipped scenarios


def test_shipped_names():
    assert shipped_scenarios() == ["east", "echelon", "paper", "v"]


@pytest.mark.parametrize("name", ["paper", "v", "echelon", "east"])
def test_shipped_scenario_loads_round_trips_and_has_a_comment_header(name, tmp_path):
    first = resolve_scenario_path(name).read_text(encoding="utf-8").splitlines()[0]
    assert first.startswith(f"# {name}.toml:")
    s = load_scenario(name)
    assert s.name == name
    assert len(s.offsets) == s.n_uavs - 1
    again = reloaded(s, tmp_path / "resolved.toml")
    assert again == s
    # Writing the reloaded one gives the same text (the writer is deterministic).
    assert scenario_to_toml(again) == scenario_to_toml(s)


def test_paper_scenario_is_sec_iv():
    s = load_scenario("paper")
    assert (s.n_uavs, s.dt, s.duration, s.seed, s.n_ticks) == (25, 0.01, 80.0, 1, 8000)
    assert s.offsets == ((3.0, 0.0, 0.0),) * 24
    assert s.vnf_gains == VnfGains()
    assert s.local_gains == LocalGains()
    assert s.airframe == Airframe()
    assert s.true_aero == TRUE_AERO
    assert s.estimated_aero == ESTIMATED_AERO
    assert s.operator.scale == OperatorScale()
    assert (s.initial.speed, s.initial.formation_error, s.initial.tracking_error) == (15, 1, 1)
    assert s.information.pattern == "chain"
    assert s.information.link_delay_ticks == 0
    assert s.operator.kind == "script"


def integral(seg: Segment) -> float:
    """Time integral of a smooth trapezoid: each smoothstep edge contributes ramp / 2."""
    return seg.end - seg.start - seg.ramp


def test_paper_manoeuvre_amplitudes():
    segs = load_scenario("paper").operator.segments
    loop1, loop2, loop3, down, up = segs
    assert integral(loop1) * loop1.u[1] == pytest.approx(2 * math.pi, rel=1e-12)
    assert integral(loop2) * loop2.u[1] == pytest.approx(-2 * math.pi, rel=1e-12)
    # Inside loop: nose up is u3 < 0 (e2^T w_ref = -eta3 u3, Sec. IV).
    assert integral(loop3) * loop3.u[2] == pytest.approx(-2 * math.pi, rel=1e-12)
    # Descent: nose down (u3 > 0) then back up by the same angle.
    assert integral(down) * down.u[2] == pytest.approx(0.15)
    assert integral(up) * up.u[2] == pytest.approx(-0.15)
    assert [(s.start, s.end) for s in segs] == [(5, 16), (21, 35), (41, 50), (60, 62.5), (67.5, 70)]


def test_east_turns_ninety_degrees_right():
    s = load_scenario("east")
    assert s.n_uavs == 5 and s.duration == 60.0
    (turn,) = s.operator.segments
    # A right turn is a positive body yaw rate, e3^T w_ref = -eta2 u2 > 0. It is a level
    # coordinated turn: body yaw and pitch rates psi_dot (cos phi, sin phi) with
    # tan phi = V psi_dot / g, so |(u2, u3)| is the heading rate psi_dot, 90 deg over the turn.
    assert -s.operator.scale.eta2 * turn.u[1] > 0 and -s.operator.scale.eta3 * turn.u[2] > 0
    psi_dot = math.hypot(turn.u[1], turn.u[2])
    assert psi_dot * integral(turn) == pytest.approx(math.pi / 2, abs=1e-3)
    tan_phi = s.initial.speed * psi_dot / s.airframe.g
    assert abs(turn.u[2] / turn.u[1]) == pytest.approx(tan_phi, abs=1e-3)


def test_v_and_echelon_offsets():
    v = load_scenario("v")
    assert v.n_uavs == 9 and v.duration == 40.0
    assert [l_j[1] for l_j in v.offsets] == [(-1) ** j * 2.0 * (j + 1) for j in range(8)]
    e = load_scenario("echelon")
    assert e.n_uavs == 10 and e.duration == 55.0
    assert e.offsets == ((3.0, 2.0, 0.0),) * 9
    assert len(e.operator.segments) == 1


# ---------------------------------------------------------------------------------------------
# Resolution and defaults


def test_unknown_bare_name_lists_shipped():
    with pytest.raises(ScenarioError, match="scenario: unknown scenario 'nope'.*paper"):
        resolve_scenario_path("nope")


def test_missing_file():
    with pytest.raises(ScenarioError, match="no such file"):
        load_scenario("/nonexistent/x.toml")


def test_minimal_file_takes_defaults(tmp_path):
    s = load_scenario(write(tmp_path))
    assert s.offsets == ((3.0, 0.0, 0.0),) * 2
    assert s.n_ticks == 100
    assert s.wind_seed == 0
    assert s.vnf_gains == VnfGains() and s.local_gains == LocalGains()
    assert s.operator.segments == () and s.operator.kind == "script"
    assert s.initial.thrust is None and s.initial.file is None


def test_int_accepted_for_float(tmp_path):
    s = load_scenario(write(tmp_path, "[vnf_gains]\nk_h = 2\n", duration="3"))
    assert s.duration == 3.0 and isinstance(s.duration, float)
    assert s.vnf_gains.k_h == 2.0 and isinstance(s.vnf_gains.k_h, float)


def test_single_uav(tmp_path):
    s = load_scenario(write(tmp_path, n_uavs="1"))
    assert s.offsets == ()
    assert reloaded(s, tmp_path / "r.toml") == s


def test_files_resolved_against_scenario_folder(tmp_path):
    (tmp_path / "sub").mkdir()
    (tmp_path / "sub" / "init.npz").write_bytes(b"")
    (tmp_path / "sub" / "pilot.csv").write_text("t,u1,u2,u3\n0,0,0,0\n1,0,0,0\n")
    extra = '[initial]\nfile = "sub/init.npz"\n[operator]\nkind = "trace"\nfile = "sub/pilot.csv"\n'
    s = load_scenario(write(tmp_path, extra))
    assert s.initial.file == str((tmp_path / "sub" / "init.npz").resolve())
    assert s.operator.file == str((tmp_path / "sub" / "pilot.csv").resolve())
    assert Path(s.operator.file).is_absolute()
    # The resolved config, written elsewhere, still points at the same files.
    other = tmp_path / "elsewhere"
    other.mkdir()
    assert reloaded(s, other / "r.toml") == s


def test_round_trip_of_every_field(tmp_path):
    extra = """
[formation]
offsets = [[3.0, 1.0, -0.5], [2.5, -1.0, 0.25]]
[wind]
constant = [1.0, -2.0, 0.1]
turbulence_sigma = 0.5
turbulence_length = 150.0
seed = 7
[initial]
thrust = 2.6
altitude = 50.0
[aero.true]
C0_Z = 0.2
[information]
pattern = "previous-tick"
predictor = true
link_delay_ticks = 3
[output]
record_every = 10
[operator.scale]
eta2 = 0.5
[[operator.segments]]
start = 1.0
end = 3.0
ramp = 0.5
u = [0.1, 0.2, 0.3]
"""
    s = load_scenario(write(tmp_path, extra, description='"quote \\" and\\nnewline \\u00e9"'))
    assert s.description == 'quote " and\nnewline \u00e9'
    assert s.true_aero == dataclasses.replace(TRUE_AERO, C0_Z=0.2)
    assert s.wind_seed == 7
    assert reloaded(s, tmp_path / "r.toml") == s


def test_dumps_toml_parses_back():
    table = {
        "a": 1,
        "b": 1e-7,
        "c": "x\ty\u0001",
        "d": [1.0, 2.0],
        "t": {"x": True, "u": {"v": 0.1}},
        "arr": [{"k": 1}, {"k": 2}],
        "empty": [],
    }
    assert tomllib.loads(dumps_toml(table)) == table


# ---------------------------------------------------------------------------------------------
# Refusals: every one names its key path


REFUSALS = [
    # (top-level replacements, extra tables, substring the message must contain)
    ({}, "[vnf_gains]\nkh = 1.0\n", "vnf_gains.kh: unknown key (did you mean 'k_h'?)"),
    ({"nmae": '"x"'}, "", "nmae: unknown key (did you mean 'name'?)"),
    ({}, "[formaton]\noffset = [3.0, 0.0, 0.0]\n", "formaton: unknown key"),
    ({}, "[aero.true]\nC0_z = 0.1\n", "aero.true.C0_z: unknown key (did you mean 'C0_Z'?)"),
    ({}, "[aero.truth]\nC0_Z = 0.1\n", "aero.truth: unknown key"),
    ({}, "[operator.scale]\neta4 = 1.0\n", "operator.scale.eta4: unknown key"),
    ({}, segment(more="up = 1\n"), "operator.segments[0].up: unknown key"),
    ({}, "[initial]\nsped = 15.0\n", "initial.sped: unknown key (did you mean 'speed'?)"),
    ({"name": None}, "", "name: missing"),
    ({"seed": None}, "", "seed: missing"),
    ({"name": "1"}, "", "name: expected a string"),
    ({"name": '" "'}, "", "name: must not be empty"),
    ({"n_uavs": "3.0"}, "", "n_uavs: expected an integer"),
    ({"n_uavs": "true"}, "", "n_uavs: expected an integer"),
    ({"n_uavs": "0"}, "", "n_uavs: must be >= 1"),
    ({"dt": "true"}, "", "dt: expected a number, got a boolean"),
    ({"dt": '"0.01"'}, "", "dt: expected a number, got a string"),
    ({"dt": "0.0"}, "", "dt: must be in (0, 0.02]"),
    ({"dt": "-0.01"}, "", "dt: must be in (0, 0.02]"),
    ({"dt": "0.03"}, "", "unstable for dt >= 0.042 s and rings above 0.021 s"),
    ({"dt": "nan"}, "", "dt: must be finite"),
    ({"duration": "0.0"}, "", "duration: must be > 0"),
    ({"duration": "inf"}, "", "duration: must be finite"),
    ({"duration": "0.001"}, "", "duration: shorter than one tick"),
    ({"seed": "-1"}, "", "seed: must be >= 0"),
    ({}, "[formation]\noffset = [-1.0, 0.0, 0.0]\n", "formation.offset: l_j(1) must be > 0"),
    ({}, "[formation]\noffset = [0.0, 1.0, 0.0]\n", "formation.offset: l_j(1) must be > 0"),
    ({}, "[formation]\noffset = [3.0, 0.0]\n", "formation.offset: expected an array of 3"),
    ({}, "[formation]\noffset = [3.0, nan, 0.0]\n", "formation.offset[1]: must be finite"),
    (
        {},
        "[formation]\noffsets = [[3.0, 0.0, 0.0], [-3.0, 0.0, 0.0]]\n",
        "formation.offsets[1]: l_j(1) must be > 0 (got -3.0)",
    ),
    (
        {},
        "[formation]\noffsets = [[3.0, 0.0, 0.0]]\n",
        "formation.offsets: need exactly n_uavs - 1 = 2 offsets",
    ),
    (
        {},
        "[formation]\noffset = [3.0, 0.0, 0.0]\noffsets = [[3.0, 0.0, 0.0], [3.0, 0.0, 0.0]]\n",
        "formation.offsets: give either",
    ),
    ({}, "[vnf_gains]\nk_h = 0.0\n", "vnf_gains.k_h: must be > 0"),
    ({}, "[vnf_gains]\ngamma1 = -0.1\n", "vnf_gains.gamma1: must be > 0"),
    ({}, "[vnf_gains]\nk1 = inf\n", "vnf_gains.k1: must be finite"),
    ({}, "[local_gains]\nk = -48.0\n", "local_gains.k: must be > 0"),
    ({}, "[local_gains]\neps = 4.0\n", "local_gains.eps: must be < local_gains.b_a = 4.0"),
    ({}, "[local_gains]\nb_a = 0.5\n", "local_gains.eps: must be < local_gains.b_a = 0.5"),
    ({}, "[airframe]\nmass = 0.0\n", "airframe.mass: must be > 0"),
    ({}, "[aero.estimated]\nCA_X = nan\n", "aero.estimated.CA_X: must be finite"),
    ({}, "[operator.scale]\neta1 = 0.0\n", "operator.scale.eta1: must be > 0"),
    ({}, "[wind]\nconstant = [1.0, 2.0, inf]\n", "wind.constant[2]: must be finite"),
    ({}, "[wind]\nturbulence_sigma = -1.0\n", "wind.turbulence_sigma: must be >= 0"),
    ({}, "[wind]\nturbulence_length = 0.0\n", "wind.turbulence_length: must be > 0"),
    ({}, "[wind]\nseed = 1.5\n", "wind.seed: expected an integer"),
    ({}, "[initial]\nspeed = 0.0\n", "initial.speed: must be > 0"),
    ({}, "[initial]\nformation_error = -1.0\n", "initial.formation_error: must be >= 0"),
    ({}, "[initial]\nthrust = nan\n", "initial.thrust: must be finite"),
    ({}, '[initial]\nfile = "missing.npz"\n', "initial.file: no such file"),
    ({}, '[information]\npattern = "ring"\n', "information.pattern: must be one of"),
    ({}, "[information]\npredictor = 1\n", "information.predictor: expected true or false"),
    ({}, "[information]\nlink_delay_ticks = -1\n", "information.link_delay_ticks: must be >= 0"),
    ({}, "[output]\nrecord_every = 0\n", "output.record_every: must be >= 1"),
    ({}, '[operator]\nkind = "joystick"\n', "operator.kind: must be one of"),
    ({}, '[operator]\nkind = "trace"\n', "operator.file: required"),
    ({}, '[operator]\nkind = "trace"\nfile = "missing.csv"\n', "operator.file: no such file"),
    ({}, '[operator]\nfile = "x.csv"\n', 'operator.file: only used with operator.kind = "trace"'),
    ({}, "[operator]\nsegments = 3\n", "operator.segments: expected an array of tables"),
    ({}, "[operator]\nsegments = [1]\n", "operator.segments[0]: expected a table"),
    ({"vnf_gains": "1"}, "", "vnf_gains: expected a table"),
    ({}, segment(start="2.0"), "operator.segments[0].end: must be > start"),
    ({}, segment(ramp="0.0"), "operator.segments[0].ramp: must be > 0"),
    ({}, segment(ramp="1.5"), "operator.segments[0].ramp: 2 * ramp must be <= end - start"),
    ({}, segment(u=None), "operator.segments[0].u: missing"),
    ({}, segment(u="[0.0, nan, 0.0]"), "operator.segments[0].u[1]: must be finite"),
]


@pytest.mark.parametrize(("top", "extra", "message"), REFUSALS)
def test_refusal_names_key(tmp_path, top, extra, message):
    with pytest.raises(ScenarioError, match=re.escape(message)):
        load_scenario(write(tmp_path, extra, **top))


def test_trace_with_segments_refused(tmp_path):
    (tmp_path / "p.csv").write_text("t,u1,u2,u3\n0,0,0,0\n1,0,0,0\n")
    extra = '[operator]\nkind = "trace"\nfile = "p.csv"\n' + segment()
    with pytest.raises(ScenarioError, match=r"operator\.segments: only used with"):
        load_scenario(write(tmp_path, extra))


def test_invalid_toml(tmp_path):
    path = tmp_path / "bad.toml"
    path.write_text("name = \n", encoding="utf-8")
    with pytest.raises(ScenarioError, match="not valid TOML"):
        load_scenario(path)


def test_scenario_error_is_value_error():
    assert issubclass(ScenarioError, ValueError)


# ---------------------------------------------------------------------------------------------
# Overrides


def test_overrides_apply():
    s = load_scenario(
        "paper",
        [
            "n_uavs=5",
            "information.pattern=previous-tick",
            "vnf_gains.k_h=1.0",
            "formation.offset=[2.0,1.0,0.0]",
            "duration=10",
            "information.predictor=true",
            'description="a b"',
        ],
    )
    assert s.n_uavs == 5
    assert s.information.pattern == "previous-tick" and s.information.predictor is True
    assert s.vnf_gains.k_h == 1.0
    assert s.offsets == ((2.0, 1.0, 0.0),) * 4
    assert s.duration == 10.0 and s.n_ticks == 1000
    assert s.description == "a b"
    # Everything not overridden is unchanged.
    assert s.local_gains == load_scenario("paper").local_gains


def test_override_creates_missing_tables(tmp_path):
    s = load_scenario(write(tmp_path), ["aero.true.C0_Z=0.2", "wind.constant=[1, 0, 0]"])
    assert s.true_aero.C0_Z == 0.2
    assert s.wind.constant == (1.0, 0.0, 0.0)


def test_override_offset_broadcasts_and_offsets_must_fit():
    # paper.toml uses `offset`: a new n_uavs simply broadcasts it.
    assert len(load_scenario("paper", ["n_uavs=3"]).offsets) == 2
    # v.toml uses `offsets` (8 of them): 5 UAVs do not fit.
    with pytest.raises(ScenarioError, match="formation.offsets: need exactly n_uavs - 1 = 4"):
        load_scenario("v", ["n_uavs=5"])
    # Replacing `offsets` by `offset` drops the file's list.
    broadcast = load_scenario("v", ["n_uavs=5", "formation.offset=[3,0,0]"])
    assert broadcast.offsets == ((3.0, 0.0, 0.0),) * 4


@pytest.mark.parametrize(
    ("override", "message"),
    [
        ("n_uavs", "--set 'n_uavs': expected KEY=VALUE"),
        ("=5", "empty key"),
        ("a..b=1", "empty key"),
        ("vnf_gains.kh=1.0", "vnf_gains.kh: unknown key (did you mean 'k_h'?)"),
        ("vnf_gains.k_h=-1", "vnf_gains.k_h: must be > 0"),
        ("dt=0.05", "dt: must be in (0, 0.02]"),
        ("n_uavs=five", "n_uavs: expected an integer, got a string 'five'"),
        ("information.pattern=ring", "information.pattern: must be one of"),
        ("information.link_delay_ticks=-2", "information.link_delay_ticks: must be >= 0"),
        ("name.x=1", "name.x: name is not a table"),
        ("formation.offset=[0,0,0]", "formation.offset: l_j(1) must be > 0"),
        ("operator.kind=trace", "operator.file: required"),
        ("initial.file=nowhere.npz", "initial.file: no such file"),
        ("dt=1\nseed = 3", "dt: expected a number, got a string"),
    ],
)
def test_override_refusals(override, message):
    with pytest.raises(ScenarioError, match=re.escape(message)):
        load_scenario("paper", [override])


def test_override_path_relative_to_cwd(tmp_path, monkeypatch):
    (tmp_path / "pilot.csv").write_text("t,u1,u2,u3\n0,0,0,0\n1,0,0,0\n")
    monkeypatch.chdir(tmp_path)
    s = load_scenario(
        "paper", ["operator.kind=trace", "operator.file=pilot.csv", "operator.segments=[]"]
    )
    assert s.operator.file == str((tmp_path / "pilot.csv").resolve())


def test_apply_overrides_does_not_mutate():
    raw = {"vnf_gains": {"k_h": 0.5}}
    out = apply_overrides(raw, ["vnf_gains.k_h=2.0"])
    assert raw == {"vnf_gains": {"k_h": 0.5}} and out == {"vnf_gains": {"k_h": 2.0}}


def test_scenario_is_frozen():
    s = load_scenario("east")
    with pytest.raises(dataclasses.FrozenInstanceError):
        s.n_uavs = 3  # type: ignore[misc]
    assert isinstance(s, Scenario)
