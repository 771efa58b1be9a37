"""Wire messages: bit-identical round trips, the CRC32 integrity check, every refusal reason,
fuzzing, LinkGuard."""

from __future__ import annotations

import math
import struct
import zlib
from dataclasses import replace

import msgpack
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from platoon.common import wire
from platoon.common.link_guard import LinkGuard
from platoon.common.wire import (
    MAX_PAYLOAD,
    REASONS,
    DecodeError,
    EncodeError,
    EventMsg,
    LeaderCmdMsg,
    TickMsg,
    UavCmdMsg,
    UavStateMsg,
    VnfMsg,
    decode,
    encode,
    messages_equal,
)

# ---------------------------------------------------------------------------------------------
# Sample messages


def rot_z(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def rot_from_quat(q: np.ndarray) -> np.ndarray:
    w, x, y, z = q / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def sample_messages() -> list:
    return [
        VnfMsg(
            j=3,
            tick=12345,
            t=123.45,
            p=np.array([100.0, -20.5, -0.0]),
            R=rot_z(0.3),
            s=15.0,
            s_dot=1e-300,
            w=np.array([0.01, -0.02, 0.3]),
            w_dot=np.array([1e-3, 5e-324, -3e-3]),
            s_ddot=-0.5,
            u_LI=0.1 + 0.2,
            theta=-1.0 / 3.0,
        ),
        UavStateMsg(
            j=25,
            tick=0,
            t=0.0,
            p=np.array([1.0, 2.0, -100.0]),
            R=rot_from_quat(np.array([0.9, 0.1, -0.2, 0.3])),
            p_dot=np.array([15.0, 0.1, -0.2]),
            p_ddot=np.array([0.0, 9.81, 1e308]),
            f_t=12.5,
            v_w=np.array([math.pi, -math.e, 0.0]),
            v_w_dot=np.zeros(3),
        ),
        UavCmdMsg(j=1, tick=wire.MAX_TICK, f_t_dot=-3.25, omega_B=np.array([0.1, -0.2, 1 / 7])),
        LeaderCmdMsg(tick=7, t=0.07, u=np.array([0.0, 0.5, -0.5]), u_dot=np.array([1.0, 0, 0])),
        EventMsg(tick=9, t=0.09, source="agent/7", kind="deadline-miss", detail="späť 2 ticks"),
        TickMsg(tick=2**26, t=-0.0),
    ]


def as_wire_dict(msg) -> dict:
    return msgpack.unpackb(wire.strip_checksum(encode(msg)), raw=False)


def pack(d) -> bytes:
    """A hand-built msgpack value framed with a valid checksum (so the field checks run)."""
    return wire.add_checksum(msgpack.packb(d, use_bin_type=True))


def reason_of(data, expected=None, decoder=decode) -> str:
    with pytest.raises(DecodeError) as info:
        decoder(data, expected)
    assert info.value.reason in REASONS
    return info.value.reason


def batch_reason(data, expected=None) -> str:
    return reason_of(data, expected, wire.decode_many)


def encode_reason(encoder, value) -> str:
    with pytest.raises(EncodeError) as info:
        encoder(value)
    return info.value.reason


# ---------------------------------------------------------------------------------------------
# Round trips


@pytest.mark.parametrize("msg", sample_messages(), ids=lambda m: type(m).__name__)
def test_round_trip_is_bit_identical(msg):
    data = encode(msg)
    back = decode(data, type(msg))
    assert type(back) is type(msg)
    assert messages_equal(back, msg)
    assert encode(back) == data  # bytes identical too
    for name in back.__slots__:
        a, b = getattr(msg, name), getattr(back, name)
        if isinstance(a, np.ndarray):
            assert b.dtype == np.float64 and b.shape == a.shape
            assert a.tobytes() == b.tobytes()
            assert not b.flags.writeable
        elif isinstance(a, float):
            assert struct.pack("<d", a) == struct.pack("<d", b)
        else:
            assert a == b and type(a) is type(b)


def test_negative_zero_survives():
    msg = sample_messages()[0]
    back = decode(encode(msg))
    assert math.copysign(1.0, back.p[2]) == -1.0


def test_messages_equal_sees_one_bit():
    a = sample_messages()[0]
    d = as_wire_dict(a)
    d["theta"] = np.nextafter(d["theta"], 1.0)
    b = decode(pack(d))
    assert not messages_equal(a, b)
    assert messages_equal(a, decode(encode(a)))
    assert not messages_equal(a, sample_messages()[1])


def test_decode_accepts_bytearray_and_memoryview():
    data = encode(sample_messages()[2])
    assert messages_equal(decode(bytearray(data)), decode(memoryview(data)))


def test_ints_are_accepted_for_floats_and_bools_are_not():
    d = as_wire_dict(sample_messages()[2])
    d["f_t_dot"] = 3
    d["omega_B"] = [1, 2, 3.5]
    msg = decode(pack(d))
    assert msg.f_t_dot == 3.0 and type(msg.f_t_dot) is float
    assert msg.omega_B.dtype == np.float64 and msg.omega_B.tolist() == [1.0, 2.0, 3.5]
    d["f_t_dot"] = True
    assert reason_of(pack(d)) == "bad-type"


finite = st.floats(allow_nan=False, allow_infinity=False)
vec3 = st.lists(finite, min_size=3, max_size=3).map(np.array)
quat = st.lists(st.floats(-1, 1), min_size=4, max_size=4).filter(
    lambda q: sum(x * x for x in q) > 1e-3
)
rot = quat.map(lambda q: rot_from_quat(np.array(q)))
tick = st.integers(0, wire.MAX_TICK)
index = st.integers(1, 10_000)


@settings(max_examples=200, deadline=None)
@given(j=index, tk=tick, t=finite, p=vec3, R=rot, s=finite, w=vec3, w_dot=vec3, x=finite, y=finite)
def test_vnf_round_trip_property(j, tk, t, p, R, s, w, w_dot, x, y):
    msg = VnfMsg(
        j=j, tick=tk, t=t, p=p, R=R, s=s, s_dot=x, w=w, w_dot=w_dot, s_ddot=y, u_LI=-x, theta=s
    )
    assert messages_equal(decode(encode(msg), VnfMsg), msg)


@settings(max_examples=100, deadline=None)
@given(source=st.text(max_size=50), kind=st.text(max_size=50), detail=st.text(max_size=500))
def test_event_round_trip_property(source, kind, detail):
    msg = EventMsg(tick=1, t=0.0, source=source, kind=kind, detail=detail)
    assert messages_equal(decode(encode(msg), EventMsg), msg)


# ---------------------------------------------------------------------------------------------
# Every refusal reason


def test_malformed():
    assert reason_of(b"") == "malformed"
    assert reason_of(b"\xc1") == "malformed"  # shorter than a checksum
    assert reason_of(b"\xc1 not msgpack") == "malformed"  # not even a map header
    assert reason_of(pack({"a": 1})[:-1] + b"\x00") == "corrupt"  # a map with a bad trailer
    assert reason_of(wire.add_checksum(b"\xc1")) == "malformed"  # never-used msgpack byte
    body = wire.strip_checksum(encode(sample_messages()[2]))
    assert reason_of(wire.add_checksum(body + b"\x00")) == "malformed"  # trailing bytes
    assert reason_of(pack([1, 2, 3])) == "malformed"  # not a map
    assert reason_of(pack(5)) == "malformed"
    assert reason_of("not bytes") == "malformed"
    assert reason_of(None) == "malformed"


# ---------------------------------------------------------------------------------------------
# The integrity check


def test_the_frame_is_the_body_and_its_crc32():
    for msg in sample_messages():
        data = encode(msg)
        body = wire.strip_checksum(data)
        assert data == body + zlib.crc32(body).to_bytes(4, "big")
        assert wire.add_checksum(body) == data
        assert messages_equal(decode(data), msg)


@pytest.mark.parametrize("msg", sample_messages(), ids=lambda m: type(m).__name__)
def test_every_flipped_byte_is_corrupt(msg):
    """A single changed byte anywhere (body or trailer) is refused as corrupt, and so are a
    truncated or an extended message; only a first byte that no longer opens a map is
    malformed (not a message at all)."""
    data = encode(msg)
    for i in range(len(data)):
        for mask in (0x01, 0x80, 0xFF):
            b = bytearray(data)
            b[i] ^= mask
            want = "corrupt" if i > 0 or wire._is_map_header(b[0]) else "malformed"
            assert reason_of(bytes(b)) == want, (i, mask)
    assert reason_of(data[:-1]) == "corrupt"
    assert reason_of(data + b"\x00") == "corrupt"
    assert reason_of(wire.strip_checksum(data)) == "corrupt"  # no checksum at all


@settings(max_examples=300, deadline=None)
@given(
    which=st.integers(0, 4),
    flips=st.lists(st.tuples(st.integers(0, 10**6), st.integers(1, 255)), min_size=1, max_size=8),
)
def test_random_corruption_is_refused_as_corrupt(which, flips):
    data = bytearray(encode(sample_messages()[which]))
    for pos, mask in flips:
        data[pos % len(data)] ^= mask
    if bytes(data) != encode(sample_messages()[which]):  # flips may cancel out
        want = "corrupt" if wire._is_map_header(data[0]) else "malformed"
        assert reason_of(bytes(data)) == want


def test_too_large():
    assert reason_of(b"\x00" * (MAX_PAYLOAD + 1)) == "too-large"
    assert reason_of(bytearray(MAX_PAYLOAD + 1)) == "too-large"
    assert reason_of(memoryview(bytes(MAX_PAYLOAD + 1))) == "too-large"
    d = as_wire_dict(sample_messages()[4])
    d["detail"] = "x" * (wire.MAX_LONG_TEXT + 1)
    assert reason_of(pack(d)) == "too-large"


def test_version_and_type():
    d = as_wire_dict(sample_messages()[0])
    for bad in (2, 0, "1", True, 1.0, None):
        assert reason_of(pack(d | {"schema": bad})) == "unknown-version", bad
    for bad in ("nope", 3, None, b"vnf"):
        assert reason_of(pack(d | {"type": bad})) == "unknown-type", bad
    assert reason_of(pack(d), UavCmdMsg) == "unexpected-type"
    for gone in ("schema", "type"):
        assert reason_of(pack({k: v for k, v in d.items() if k != gone})) == "missing-field"


def test_bad_expected_argument_is_a_programming_error():
    with pytest.raises(TypeError):
        decode(encode(sample_messages()[0]), dict)


@pytest.mark.parametrize("msg", sample_messages(), ids=lambda m: type(m).__name__)
def test_field_set(msg):
    d = as_wire_dict(msg)
    for name in msg.__slots__:
        missing = {k: v for k, v in d.items() if k != name}
        with pytest.raises(DecodeError) as info:
            decode(pack(missing))
        assert info.value.reason == "missing-field" and name in info.value.detail
    assert reason_of(pack(d | {"extra": 1.0})) == "extra-field"
    assert reason_of(pack({**d, b"j": 1})) == "extra-field"  # bytes key is not a field name
    assert reason_of(pack({**d, 1: 1.0})) == "malformed"  # msgpack map keys are str or bytes


def test_bad_types():
    d = as_wire_dict(sample_messages()[0])
    cases = {
        "j": [1.0, True, "3", None, [3]],
        "tick": [1.5, False, "7", None],
        "t": [True, "0.1", None, [0.1], b"\x00"],
        "p": [1.0, "abc", {"a": 1}, None, (1.0, 2.0, True), [1.0, 2.0, "3"]],
        "R": [None, "eye"],
    }
    for name, bads in cases.items():
        for bad in bads:
            assert reason_of(pack(d | {name: bad})) == "bad-type", (name, bad)
    e = as_wire_dict(sample_messages()[4])
    for name in ("source", "kind", "detail"):
        for bad in (1, None, b"bytes", ["a"]):
            assert reason_of(pack(e | {name: bad})) == "bad-type", (name, bad)


def test_bad_shapes():
    d = as_wire_dict(sample_messages()[0])
    for name, n in (("p", 3), ("w", 3), ("w_dot", 3), ("R", 9)):
        for m in (0, n - 1, n + 1):
            assert reason_of(pack(d | {name: [0.0] * m})) == "bad-shape", (name, m)
    assert reason_of(pack(d | {"R": [[1.0, 0, 0], [0, 1.0, 0], [0, 0, 1.0]]})) == "bad-shape"


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_non_finite(bad):
    for msg in sample_messages():
        d = as_wire_dict(msg)
        for name, v in d.items():
            if type(v) is float:
                assert reason_of(pack(d | {name: bad})) == "non-finite", name
            elif type(v) is list:
                assert reason_of(pack(d | {name: [*v[:-1], bad]})) == "non-finite", name


def test_out_of_range():
    d = as_wire_dict(sample_messages()[0])
    assert reason_of(pack(d | {"tick": -1})) == "out-of-range"
    assert reason_of(pack(d | {"j": 0})) == "out-of-range"
    assert reason_of(pack(d | {"j": -3})) == "out-of-range"
    assert decode(pack(d | {"tick": 0})).tick == 0


def test_not_rotation():
    d = as_wire_dict(sample_messages()[0])
    R = rot_z(0.3)
    bad = {
        "scaled": 1.001 * R,
        "sheared": R + np.array([[0, 1e-5, 0], [0, 0, 0], [0, 0, 0]]),
        "reflection": R @ np.diag([1.0, 1.0, -1.0]),
        "zero": np.zeros((3, 3)),
    }
    for label, M in bad.items():
        assert reason_of(pack(d | {"R": M.ravel().tolist()})) == "not-rotation", label
    # within the tolerance is accepted
    ok = R + np.array([[0, 1e-7, 0], [0, 0, 0], [0, 0, 0]])
    assert decode(pack(d | {"R": ok.ravel().tolist()})).R[0, 1] == ok[0, 1]


def test_every_reason_is_reachable():
    """The tests above cover each reason; this guards the list against unused entries."""
    d = as_wire_dict(sample_messages()[0])
    seen = {
        reason_of(b"\xc1"),
        reason_of(encode(sample_messages()[0])[:-1]),
        reason_of(b"\x00" * (MAX_PAYLOAD + 1)),
        reason_of(pack(d | {"schema": 9})),
        reason_of(pack(d | {"type": "x"})),
        reason_of(pack(d), EventMsg),
        reason_of(pack({k: v for k, v in d.items() if k != "t"})),
        reason_of(pack(d | {"zz": 0})),
        reason_of(pack(d | {"t": "x"})),
        reason_of(pack(d | {"p": [0.0]})),
        reason_of(pack(d | {"t": math.nan})),
        reason_of(pack(d | {"tick": -5})),
        reason_of(pack(d | {"R": [2.0] * 9})),
    }
    assert seen == REASONS


# ---------------------------------------------------------------------------------------------
# Encode refuses what decode would refuse


def test_encode_refusals():
    good = sample_messages()[0]
    cases = [
        ({"p": np.array([1.0, math.nan, 0.0])}, "non-finite"),
        ({"s": math.inf}, "non-finite"),
        ({"p": np.zeros(4)}, "bad-shape"),
        ({"R": np.eye(3) * 2}, "not-rotation"),
        ({"R": np.zeros(9)}, "bad-shape"),
        ({"j": 0}, "out-of-range"),
        ({"tick": -1}, "out-of-range"),
        ({"tick": 1.5}, "bad-type"),
        ({"j": True}, "bad-type"),
        ({"s": "15"}, "bad-type"),
        ({"s": None}, "bad-type"),
        ({"p": ["a", "b", "c"]}, "bad-type"),
    ]
    for change, reason in cases:
        assert encode_reason(encode, replace(good, **change)) == reason, change
    long_source = EventMsg(tick=0, t=0.0, source="x" * 300, kind="k", detail="")
    assert encode_reason(encode, long_source) == "too-large"
    with pytest.raises(TypeError):
        encode({"j": 1})
    # numpy scalars are fine
    msg = replace(good, j=np.int64(4), s=np.float32(0.5))
    assert decode(encode(msg)).j == 4


# ---------------------------------------------------------------------------------------------
# Fuzz: nothing but DecodeError, whatever the bytes

msgpack_leaf = (
    st.none()
    | st.booleans()
    | st.integers(-(2**63), 2**64 - 1)
    | st.floats()
    | st.text(max_size=20)
    | st.binary(max_size=20)
)
msgpack_value = st.recursive(
    msgpack_leaf,
    lambda inner: (
        st.lists(inner, max_size=5)
        | st.dictionaries(st.text(max_size=8) | st.binary(max_size=4), inner, max_size=5)
    ),
    max_leaves=20,
)
FIELD_NAMES = sorted({n for m in sample_messages() for n in m.__slots__} | {"schema", "type"})


def check_decode_total(data: bytes) -> None:
    try:
        msg = decode(data)
    except DecodeError as exc:
        assert exc.reason in REASONS
    else:
        assert type(msg) in wire.MESSAGE_TYPES


fuzz = settings(max_examples=400, deadline=None, suppress_health_check=[HealthCheck.too_slow])


@pytest.mark.slow
@pytest.mark.parallel
@fuzz
@given(st.binary(max_size=600))
def test_fuzz_random_bytes(data):
    check_decode_total(data)


@pytest.mark.slow
@pytest.mark.parallel
@fuzz
@given(st.dictionaries(st.sampled_from(FIELD_NAMES) | st.text(max_size=6), msgpack_value))
def test_fuzz_random_maps(d):
    check_decode_total(pack(d))


@pytest.mark.slow
@pytest.mark.parallel
@fuzz
@given(msgpack_value)
def test_fuzz_random_structures(v):
    check_decode_total(pack(v))


@pytest.mark.slow
@pytest.mark.parallel
@fuzz
@given(
    which=st.integers(0, len(sample_messages()) - 1),
    data=st.data(),
)
def test_fuzz_mutated_valid_messages(which, data):
    d = as_wire_dict(sample_messages()[which])
    keys = sorted(d)
    for _ in range(data.draw(st.integers(1, 3))):
        op = data.draw(st.sampled_from(["replace", "delete", "add", "perturb"]))
        key = data.draw(st.sampled_from(keys))
        if op == "replace":
            d[key] = data.draw(msgpack_value)
        elif op == "delete":
            d.pop(key, None)
        elif op == "add":
            d[data.draw(st.text(max_size=6))] = data.draw(msgpack_value)
        elif isinstance(d.get(key), list) and d[key]:
            i = data.draw(st.integers(0, len(d[key]) - 1))
            d[key][i] = data.draw(msgpack_leaf)
    check_decode_total(pack(d))


@pytest.mark.slow
@pytest.mark.parallel
@fuzz
@given(data=st.binary(min_size=1, max_size=40), cut=st.integers(0, 400))
def test_fuzz_truncated_and_spliced(data, cut):
    good = encode(sample_messages()[cut % 5])
    check_decode_total(good[: cut % len(good)])
    check_decode_total(good[: cut % len(good)] + data)


def test_deep_nesting_is_malformed_not_a_crash():
    data = b"\x91" * 100_000 + b"\x00"  # fixarray of fixarray of ... (too deep)
    assert reason_of(wire.add_checksum(data[: MAX_PAYLOAD - 4])) == "malformed"


# ---------------------------------------------------------------------------------------------
# The fast path (common.wire._FastPath) accepts or defers, never decides differently


def outcome(fn, *args):
    """What a call gives: ("ok", value) or ("refused", reason, detail)."""
    try:
        return ("ok", fn(*args))
    except wire.WireError as exc:
        return ("refused", exc.reason, exc.detail)


def checking_path(fn, *args):
    """fn(*args) with the fast path off: every field checked one by one."""
    saved, wire._FAST = wire._FAST, {}
    try:
        return outcome(fn, *args)
    finally:
        wire._FAST = saved


def same(a, b) -> bool:
    if a[0] != b[0]:
        return False
    if a[0] == "refused":
        return a == b
    x, y = a[1], b[1]
    return x == y if isinstance(x, bytes) else messages_equal(x, y)


@pytest.mark.parametrize("msg", sample_messages(), ids=lambda m: type(m).__name__)
def test_fast_path_takes_every_valid_message_without_text(msg):
    fast = wire._FAST.get(type(msg))
    if type(msg) is EventMsg:
        assert fast is None  # text fields: always the checking path
        return
    assert fast.plain(msg) == as_wire_dict(msg)
    back = fast.message(as_wire_dict(msg))
    assert messages_equal(back, msg)
    assert all(not getattr(back, n).flags.writeable for n in msg.__slots__ if n in ("p", "R"))
    assert same(outcome(encode, msg), checking_path(encode, msg))
    assert same(outcome(decode, encode(msg)), checking_path(decode, encode(msg)))


@pytest.mark.slow
@pytest.mark.parallel
@fuzz
@given(which=st.integers(0, len(sample_messages()) - 1), data=st.data())
def test_fast_path_decodes_exactly_as_the_checking_path(which, data):
    d = as_wire_dict(sample_messages()[which])
    for _ in range(data.draw(st.integers(1, 3))):
        key = data.draw(st.sampled_from(sorted(d)))
        if isinstance(d[key], list) and d[key] and data.draw(st.booleans()):
            i = data.draw(st.integers(0, len(d[key]) - 1))
            d[key][i] = data.draw(msgpack_leaf | st.sampled_from([math.nan, -math.inf, 1e308]))
        else:
            d[key] = data.draw(msgpack_value | st.sampled_from([math.nan, 1, True, -1, 2.5]))
    frame = pack(d)
    assert same(outcome(decode, frame), checking_path(decode, frame))


odd_values = st.sampled_from(
    [
        math.nan,
        math.inf,
        1,
        True,
        -1,
        np.float64(2.5),
        np.int64(3),
        np.array([1.0, 2.0, 3.0], dtype=np.float32),
        np.array([1, 2, 3]),
        [1.0, 2.0, 3.0],
        np.zeros(4),
        np.eye(3),
        np.eye(3)[::-1],
        np.eye(3).T,
        np.eye(3).astype(">f8"),
        np.array([1.0, 2.0, 3.0]).astype(">f8"),
        np.full((3, 3), 1e308),
        np.array([1e308, 1e308, 0.0]),
        "x",
        None,
    ]
)


@pytest.mark.slow
@pytest.mark.parallel
@fuzz
@given(which=st.integers(0, len(sample_messages()) - 2), data=st.data())
def test_fast_path_encodes_exactly_as_the_checking_path(which, data):
    msg = [m for m in sample_messages() if type(m) is not EventMsg][which]  # EventMsg: no fast path
    fields = {n: getattr(msg, n) for n in msg.__slots__}
    for _ in range(data.draw(st.integers(1, 2))):
        fields[data.draw(st.sampled_from(sorted(fields)))] = data.draw(odd_values)
    odd = type(msg)(**fields)
    assert same(outcome(encode, odd), checking_path(encode, odd))


# ---------------------------------------------------------------------------------------------
# LinkGuard


def vnf_from(j: int, tick: int) -> VnfMsg:
    return replace(sample_messages()[0], j=j, tick=tick)


def test_link_guard_accepts_in_order():
    g = LinkGuard(sender=2, max_age_ticks=5)
    for k in range(10):
        assert g.accept(vnf_from(2, k), now_tick=k) is None
    assert g.accepted == 10 and g.refused == {} and g.last_tick == 9
    assert g.age(12) == 3


def test_link_guard_refusals():
    g = LinkGuard(sender=2, max_age_ticks=5)
    assert g.age(0) is None
    assert g.accept(vnf_from(3, 0), now_tick=0) == "wrong-sender"
    assert g.accept(vnf_from(2, 10), now_tick=10) is None
    assert g.accept(vnf_from(2, 10), now_tick=10) == "duplicate"
    assert g.accept(vnf_from(2, 9), now_tick=11) == "out-of-order"
    assert g.accept(vnf_from(2, 11), now_tick=17) == "stale"  # 6 ticks old > 5
    assert g.accept(vnf_from(2, 12), now_tick=17) is None  # 5 ticks old is fine
    assert g.accept(vnf_from(2, 11), now_tick=17) == "out-of-order"
    assert g.refused == {"wrong-sender": 1, "duplicate": 1, "out-of-order": 2, "stale": 1}
    assert g.accepted == 2 and g.last_tick == 12


def test_link_guard_check_does_not_change_state():
    g = LinkGuard(sender=1, max_age_ticks=0)
    assert g.check(vnf_from(1, 4), now_tick=4) is None
    assert g.last_tick is None and g.accepted == 0
    assert g.check(vnf_from(1, 3), now_tick=4) == "stale"
    assert g.refused == {}


def test_link_guard_without_sender():
    g = LinkGuard(sender=None, max_age_ticks=2)
    cmd = LeaderCmdMsg(tick=1, t=0.01, u=np.zeros(3), u_dot=np.zeros(3))
    assert g.accept(cmd, now_tick=1) is None
    assert g.accept(vnf_from(1, 2), now_tick=2) == "wrong-sender"  # carries a sender
    assert g.accept(cmd, now_tick=2) == "duplicate"


# ---------------------------------------------------------------------------------------------
# Batches: several messages of one type in one frame (encode_batch / decode_many)


def vnf_run(n: int, first: int = 100) -> list[VnfMsg]:
    base = sample_messages()[0]
    return [replace(base, tick=first + i, s=15.0 + i / 3) for i in range(n)]


@pytest.mark.parametrize("n", [1, 2, 8, wire.MAX_BATCH])
def test_a_batch_round_trips_bit_identical_in_order(n):
    msgs = vnf_run(n)
    out = wire.decode_many(wire.encode_batch(msgs), VnfMsg)
    assert len(out) == n
    assert all(messages_equal(a, b) for a, b in zip(msgs, out, strict=True))
    for m in out:
        assert not m.p.flags.writeable


def test_decode_many_takes_a_single_message_and_decode_refuses_a_batch():
    for msg in sample_messages():
        (out,) = wire.decode_many(encode(msg))
        assert messages_equal(out, msg)
    batch = wire.encode_batch(vnf_run(3))
    assert reason_of(batch) == "unexpected-type"
    assert reason_of(batch, VnfMsg) == "unexpected-type"


def test_a_batch_of_another_type_or_a_bad_frame_is_refused():
    batch = wire.encode_batch(vnf_run(3))
    assert batch_reason(batch, UavStateMsg) == "unexpected-type"
    assert batch_reason(batch[:-1] + bytes([batch[-1] ^ 1]), VnfMsg) == "corrupt"
    cmds = [LeaderCmdMsg(tick=k, t=k / 100, u=np.zeros(3), u_dot=np.ones(3)) for k in range(3)]
    assert [m.tick for m in wire.decode_many(wire.encode_batch(cmds), LeaderCmdMsg)] == [0, 1, 2]


def batch_frame() -> dict:
    """A batch of vnf_run(3) as its frame map, built by hand (each message without the frame's
    schema and type)."""
    bodies = [as_wire_dict(m) for m in vnf_run(3)]
    for b in bodies:
        del b["schema"], b["type"]
    return {"schema": wire.SCHEMA_VERSION, "type": wire.BATCH_TAG, "of": "vnf", "msgs": bodies}


def test_a_batch_is_refused_whole_with_the_reason_of_its_worst_part():
    frame = batch_frame()
    bodies = frame["msgs"]
    assert len(wire.decode_many(pack(frame), VnfMsg)) == 3  # the hand-built frame is valid
    nan = [bodies[0], bodies[1] | {"s": math.nan}, bodies[2]]
    cases = [
        (frame | {"schema": 2}, "unknown-version"),
        (frame | {"of": "nope"}, "unknown-type"),
        (frame | {"of": 7}, "unknown-type"),
        ({k: v for k, v in frame.items() if k != "msgs"}, "missing-field"),
        (frame | {"extra": 1}, "extra-field"),
        (frame | {"msgs": {"a": 1}}, "bad-type"),
        (frame | {"msgs": []}, "bad-shape"),
        (frame | {"msgs": [bodies[0]] * (wire.MAX_BATCH + 1)}, "too-large"),
        (frame | {"msgs": [bodies[0], 5]}, "bad-type"),
        (frame | {"msgs": [bodies[0] | {"schema": 1}]}, "extra-field"),
        (frame | {"msgs": nan}, "non-finite"),
        (
            frame | {"msgs": [bodies[0], {k: v for k, v in bodies[1].items() if k != "p"}]},
            "missing-field",
        ),  # fmt: skip
        (frame | {"msgs": [bodies[0] | {"R": [2.0] * 9}]}, "not-rotation"),
    ]
    for d, reason in cases:
        assert batch_reason(pack(d), VnfMsg) == reason, (reason, d.keys())


def test_encode_batch_refuses_what_decode_many_would():
    msgs = vnf_run(3)
    for bad, reason in (([], "bad-shape"), (vnf_run(wire.MAX_BATCH + 1), "too-large")):
        assert encode_reason(wire.encode_batch, bad) == reason
    assert encode_reason(wire.encode_batch, [msgs[0], sample_messages()[2]]) == "bad-type"
    non_finite = [msgs[0], replace(msgs[1], s=math.inf)]
    assert encode_reason(wire.encode_batch, non_finite) == "non-finite"
    with pytest.raises(TypeError):
        wire.encode_batch([{"j": 1}])
    long = EventMsg(tick=0, t=0.0, source="s", kind="k", detail="\u20ac" * wire.MAX_LONG_TEXT)
    # each message fits, the frame does not
    assert encode_reason(wire.encode_batch, [long] * 8) == "too-large"
    assert len(wire.encode_batch([long] * 4)) <= MAX_PAYLOAD


@pytest.mark.slow
@pytest.mark.parallel
@fuzz
@given(which=st.integers(0, 2), data=st.data())
def test_fuzz_mutated_batches(which, data):
    """Whatever is done to a valid batch's frame map, decode_many raises DecodeError or gives
    messages of the expected type."""
    d = batch_frame()
    target = d if which == 0 else d["msgs"][which]
    key = data.draw(st.sampled_from(sorted(target)))
    if data.draw(st.booleans()):
        target[key] = data.draw(msgpack_value)
    else:
        del target[key]
    try:
        out = wire.decode_many(pack(d), VnfMsg)
    except DecodeError as exc:
        assert exc.reason in REASONS
    else:
        assert out and all(type(m) is VnfMsg for m in out)


# ---------------------------------------------------------------------------------------------
# Hostile values: ticks beyond the wire's range or far ahead, values no airframe could produce


def test_tick_beyond_max_tick_is_refused_both_ways():
    assert encode_reason(encode, TickMsg(tick=wire.MAX_TICK + 1, t=0.0)) == "out-of-range"
    body = msgpack.packb({"schema": wire.SCHEMA_VERSION, "type": "tick", "tick": 10**9, "t": 0.0})
    assert reason_of(wire.add_checksum(body)) == "out-of-range"
    vnf = msgpack.unpackb(wire.strip_checksum(encode(vnf_from(2, 5))))
    far = wire.add_checksum(msgpack.packb(vnf | {"tick": 10**9}))
    assert batch_reason(far, VnfMsg) == "out-of-range"


def test_link_guard_refuses_a_jump_ahead_without_moving():
    g = LinkGuard(sender=2, max_age_ticks=5, max_ahead=10)
    assert g.accept(vnf_from(2, 100), now_tick=100) is None
    assert g.accept(vnf_from(2, 111), now_tick=100) == "too-far-ahead"
    assert g.last_tick == 100 and g.age(103) == 3  # neither the order nor the age moved
    assert g.accept(vnf_from(2, 101), now_tick=101) is None  # the link goes on
    default = LinkGuard(sender=2, max_age_ticks=5)
    assert default.max_ahead == 1000
    assert default.accept(vnf_from(2, 1001), now_tick=0) == "too-far-ahead"
    assert default.accept(vnf_from(2, 1000), now_tick=0) is None


def test_link_guard_refuses_values_no_airframe_could_produce():
    g = LinkGuard(sender=None, max_age_ticks=5)
    huge = LeaderCmdMsg(tick=3, t=0.03, u=np.array([0.0, 1e300, 0.0]), u_dot=np.zeros(3))
    assert g.accept(huge, now_tick=3) == "implausible"
    assert g.last_tick is None and g.why(huge).startswith("u: |1e+300|")
    ok = LeaderCmdMsg(tick=3, t=0.03, u=np.array([1.0, -1.0, 0.5]), u_dot=np.array([50.0, 0, 0]))
    assert g.accept(ok, now_tick=3) is None
    state = sample_messages()[1]
    assert isinstance(state, UavStateMsg)
    assert wire.implausible(state) == "p_ddot: |1e+308| > 10000"
    sane = replace(state, p_ddot=np.array([0.0, 0.1, -9.81]))
    assert wire.implausible(sane) is None
    fast = replace(sane, p_dot=np.array([1e4, 0.0, 0.0]))
    assert wire.implausible(fast) == "p_dot: |10000| > 1000"
    spin = UavCmdMsg(j=1, tick=1, f_t_dot=0.0, omega_B=np.array([0.0, 150.0, 0.0]))
    assert wire.implausible(spin) == "omega_B: |150| > 100"
    assert wire.implausible(vnf_from(2, 1)) is None
