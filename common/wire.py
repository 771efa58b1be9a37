"""Wire messages: the only interface between the platoon's roles (agent, world, leader, monitor).

Every message is a frozen dataclass; :func:`encode` turns it into a msgpack map
``{"schema": SCHEMA_VERSION, "type": <tag>, <field>: <value>, ...}`` followed by a 4-byte
integrity check, the big-endian CRC32 (zlib.crc32) of that msgpack body, and :func:`decode`
turns bytes back into the message, verifying the checksum first and then validating everything
on the way. Arrays travel as flat lists of
float64 (row-major) and come back as read-only float64 numpy arrays of the right shape; msgpack
keeps float64 exactly, so a round trip is bit-identical (``-0.0`` included).

Symbols (NED inertial frame {O}, see docs/SYMBOLS.md and model/states.py):

    VnfMsg        state of VNF j and its tick rates, what follower j+1 needs (Sec. II-III)
    UavStateMsg   world -> agent j: the measured state of UAV j
    UavCmdMsg     agent j -> world: the control inputs of UAV j (f_t_dot, omega_B)
    LeaderCmdMsg  leader -> agent 1: the operator input u_user and its derivative
    EventMsg      faults, deadline misses, restarts, refused messages (for the monitor)
    TickMsg       world -> leader (and anyone): tick k has started, its states are out

Validation on decode raises :class:`DecodeError` and nothing else, whatever the bytes; its
``reason`` is one of :data:`REASONS`:

    malformed        not bytes at all, too short to carry a checksum, not opening with a
                     msgpack map header (not a message at all), or, checksum intact, not
                     msgpack / trailing bytes / not a map
    corrupt          a message (it opens with a map header) whose CRC32 trailer does not match
                     its body: bytes changed in transit (missing or extra bytes included);
                     checked before the body is read
    too-large        payload above MAX_PAYLOAD bytes, or a string above its length limit
    unknown-version  ``schema`` is not SCHEMA_VERSION
    unknown-type     ``type`` is not a known message tag
    unexpected-type  a valid message of another type than the one the caller expected
    missing-field / extra-field   the field set is not exactly the message's
    bad-type         wrong value type (bool is not a number, a string is not a float)
    bad-shape        an array of the wrong length
    non-finite       NaN or infinity anywhere
    out-of-range     negative tick, sender index j < 1
    not-rotation     R with max|R^T R - I| > ROTATION_TOL or det R < 0

:func:`encode` applies the same rules and raises :class:`EncodeError` (same reasons), so a
sender never puts a message on the wire that a receiver would refuse.

Batches. :func:`encode_batch` puts 1..MAX_BATCH messages of one type in one frame, the map
``{"schema": SCHEMA_VERSION, "type": "batch", "of": <tag>, "msgs": [<field map>, ...]}`` (each
message's fields without the header) with the same CRC32 trailer; :func:`decode_many` reads a
frame that is either a single message or a batch and returns the list of its messages, each
validated as :func:`decode` validates one. A batch is refused whole if any part of it is bad,
so a receiver never acts on part of a frame. :func:`decode` refuses a batch
("unexpected-type"): a key that may carry batches (``vnf/<j>``: an agent puts the VNF ticks it
runs ahead in one wake as one batch, agent/main.py) is read with decode_many.

:class:`LinkGuard` is the receiver-side check applied after decoding: expected sender, no
duplicate or older tick, not older than a staleness limit; it sees a batch's messages one by
one, in order.
"""

from __future__ import annotations

import math
import numbers
import operator
import zlib
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, fields
from typing import Any, ClassVar

import msgpack
import numpy as np

SCHEMA_VERSION = 1
MAX_PAYLOAD = 64 * 1024  # bytes, checksum included; anything larger is refused unread
CHECKSUM_BYTES = 4  # the CRC32 trailer
ROTATION_TOL = 1e-6  # max |(R^T R - I)_ik| accepted for a rotation
MAX_SHORT_TEXT = 256  # characters in EventMsg.source / .kind
MAX_LONG_TEXT = 4096  # characters in EventMsg.detail
BATCH_TAG = "batch"  # the type of a frame of several messages (encode_batch)
MAX_BATCH = 64  # messages in one batch

REASONS = frozenset(
    {
        "malformed",
        "corrupt",
        "too-large",
        "unknown-version",
        "unknown-type",
        "unexpected-type",
        "missing-field",
        "extra-field",
        "bad-type",
        "bad-shape",
        "non-finite",
        "out-of-range",
        "not-rotation",
    }
)


class WireError(ValueError):
    """A message refused by :func:`encode` or :func:`decode`; ``reason`` is in REASONS."""

    def __init__(self, reason: str, detail: str = "") -> None:
        assert reason in REASONS, reason
        super().__init__(reason, detail)
        self.reason = reason
        self.detail = detail

    def __str__(self) -> str:
        return f"{self.reason}: {self.detail}" if self.detail else self.reason


class DecodeError(WireError):
    """Bytes refused by :func:`decode`."""


class EncodeError(WireError):
    """A message refused by :func:`encode`."""


# ---------------------------------------------------------------------------------------------
# Field kinds. Each message field carries its kind in the dataclass field metadata.

_INDEX = "index"  # int >= 1 (UAV / VNF index j)
_TICK = "tick"  # int >= 0
_FLOAT = "float"  # finite float
_VEC3 = "vec3"  # (3,) finite float64
_ROT = "rot"  # (3, 3) finite float64 rotation matrix
_TEXT = "text"  # str, bounded length (metadata "max_len")


def _index() -> Any:
    return field(metadata={"wire": _INDEX})


def _tick() -> Any:
    return field(metadata={"wire": _TICK})


def _float() -> Any:
    return field(metadata={"wire": _FLOAT})


def _vec3() -> Any:
    return field(metadata={"wire": _VEC3})


def _rot() -> Any:
    return field(metadata={"wire": _ROT})


def _text(max_len: int) -> Any:
    return field(metadata={"wire": _TEXT, "max_len": max_len})


# ---------------------------------------------------------------------------------------------
# Messages


@dataclass(frozen=True, slots=True, kw_only=True, eq=False)
class VnfMsg:
    """State of VNF j at a tick and its tick rates: what follower j+1 needs (Sec. II, (16)-(18)).

    eq=False: numpy fields make ``==`` ambiguous; compare with :func:`messages_equal`.
    """

    TAG: ClassVar[str] = "vnf"
    j: int = _index()  # sender: VNF / agent index, 1 = head
    tick: int = _tick()
    t: float = _float()  # simulation time [s]
    p: np.ndarray = _vec3()  # p_N, VNF position in {O} [m]
    R: np.ndarray = _rot()  # R_N, VNF attitude (body -> {O})
    s: float = _float()  # forward speed [m/s], v_N = s e1
    s_dot: float = _float()  # [m/s^2]
    w: np.ndarray = _vec3()  # omega_N, VNF body rate [rad/s]
    w_dot: np.ndarray = _vec3()  # its rate this tick [rad/s^2]
    s_ddot: float = _float()  # forward jerk this tick [m/s^3]
    u_LI: float = _float()  # roll-law state u_LI^ref of (11) [rad/s]
    theta: float = _float()  # filtered bank-angle error of (12) [rad]


@dataclass(frozen=True, slots=True, kw_only=True, eq=False)
class UavStateMsg:
    """World -> agent j: the measured state of UAV j at a tick (Sec. IV assumes all measured)."""

    TAG: ClassVar[str] = "uav_state"
    j: int = _index()  # UAV index
    tick: int = _tick()
    t: float = _float()  # simulation time [s]
    p: np.ndarray = _vec3()  # p_B, UAV position in {O} [m]
    R: np.ndarray = _rot()  # R_B, UAV attitude (body -> {O})
    p_dot: np.ndarray = _vec3()  # inertial velocity [m/s]
    p_ddot: np.ndarray = _vec3()  # inertial acceleration (accelerometer) [m/s^2]
    f_t: float = _float()  # thrust along body e1 [N]
    v_w: np.ndarray = _vec3()  # wind velocity in {O} [m/s]
    v_w_dot: np.ndarray = _vec3()  # its rate [m/s^2]


@dataclass(frozen=True, slots=True, kw_only=True, eq=False)
class UavCmdMsg:
    """Agent j -> world: the control inputs of UAV j for a tick."""

    TAG: ClassVar[str] = "uav_cmd"
    j: int = _index()  # UAV index (sender agent)
    tick: int = _tick()
    f_t_dot: float = _float()  # thrust rate [N/s]
    omega_B: np.ndarray = _vec3()  # body rate command [rad/s]


@dataclass(frozen=True, slots=True, kw_only=True, eq=False)
class LeaderCmdMsg:
    """Leader -> agent 1: the 3-DOF operator input u_user and its time derivative."""

    TAG: ClassVar[str] = "leader_cmd"
    tick: int = _tick()
    t: float = _float()  # simulation time [s]
    u: np.ndarray = _vec3()  # u_user = (u1, u2, u3)
    u_dot: np.ndarray = _vec3()  # its rate [1/s]


@dataclass(frozen=True, slots=True, kw_only=True, eq=False)
class EventMsg:
    """Something the monitor should know: a fault, a deadline miss, a restart, a refusal."""

    TAG: ClassVar[str] = "event"
    tick: int = _tick()
    t: float = _float()  # simulation time [s]
    source: str = _text(MAX_SHORT_TEXT)  # role that saw it, e.g. "agent/7"
    kind: str = _text(MAX_SHORT_TEXT)  # e.g. "deadline-miss", "refused", "restart"
    detail: str = _text(MAX_LONG_TEXT)  # free text


@dataclass(frozen=True, slots=True, kw_only=True, eq=False)
class TickMsg:
    """World -> leader (and monitors): the announcement that tick k has started (its UAV states
    are published alongside). Key: ``platoon/<run>/world/tick`` (common.roles.world_tick_key)."""

    TAG: ClassVar[str] = "tick"
    tick: int = _tick()
    t: float = _float()  # simulation time k dt [s]


Message = VnfMsg | UavStateMsg | UavCmdMsg | LeaderCmdMsg | EventMsg | TickMsg
MESSAGE_TYPES: tuple[type, ...] = (
    VnfMsg,
    UavStateMsg,
    UavCmdMsg,
    LeaderCmdMsg,
    EventMsg,
    TickMsg,
)

# per class: tuple of (name, kind, max_len); per tag: the class
_SCHEMAS: dict[type, tuple[tuple[str, str, int], ...]] = {
    cls: tuple((f.name, f.metadata["wire"], f.metadata.get("max_len", 0)) for f in fields(cls))
    for cls in MESSAGE_TYPES
}
_BY_TAG: dict[str, type] = {cls.TAG: cls for cls in MESSAGE_TYPES}
_FIELD_SETS: dict[type, frozenset[str]] = {
    cls: frozenset(name for name, _, _ in spec) for cls, spec in _SCHEMAS.items()
}
_HEADER = frozenset({"schema", "type"})
_BATCH_KEYS = frozenset({"schema", "type", "of", "msgs"})


# ---------------------------------------------------------------------------------------------
# Validation of wire values (plain Python: msgpack's output, or encode's input made plain).
# Each returns the normalised wire value or raises WireError subclass `err`.


def _check_int(v: Any, name: str, lo: int, err: type[WireError]) -> int:
    if type(v) is not int:  # bool is not an int here
        raise err("bad-type", f"{name}: expected int, got {type(v).__name__}")
    if v < lo:
        raise err("out-of-range", f"{name}: {v} < {lo}")
    return v


def _check_float(v: Any, name: str, err: type[WireError]) -> float:
    tv = type(v)
    if tv is not float:
        if tv is not int:
            raise err("bad-type", f"{name}: expected float, got {tv.__name__}")
        v = float(v)
    if not math.isfinite(v):
        raise err("non-finite", f"{name}: {v}")
    return v


def _check_floats(v: Any, name: str, n: int, err: type[WireError]) -> list[float]:
    if type(v) is not list:
        raise err("bad-type", f"{name}: expected a list of {n} floats, got {type(v).__name__}")
    if len(v) != n:
        raise err("bad-shape", f"{name}: expected {n} values, got {len(v)}")
    isfinite = math.isfinite
    for i, x in enumerate(v):
        if type(x) is not float:
            if type(x) is not int:
                raise err("bad-type", f"{name}[{i}]: expected float, got {type(x).__name__}")
            v = [float(y) if type(y) is int else y for y in v]
            return _check_floats(v, name, n, err)
        if not isfinite(x):
            raise err("non-finite", f"{name}[{i}]: {x}")
    return v


def _check_rotation(r: list[float], name: str, err: type[WireError]) -> None:
    """max |(R^T R - I)_ik| <= ROTATION_TOL and det R > 0, R given row-major as 9 floats."""
    a, b, c, d, e, f, g, h, i = r
    dev = max(
        abs(a * a + d * d + g * g - 1.0),
        abs(b * b + e * e + h * h - 1.0),
        abs(c * c + f * f + i * i - 1.0),
        abs(a * b + d * e + g * h),
        abs(a * c + d * f + g * i),
        abs(b * c + e * f + h * i),
    )
    if not dev <= ROTATION_TOL:
        raise err("not-rotation", f"{name}: max|R^T R - I| = {dev:.3g} > {ROTATION_TOL:g}")
    det = a * (e * i - f * h) - b * (d * i - f * g) + c * (d * h - e * g)
    if det < 0.0:
        raise err("not-rotation", f"{name}: det R = {det:.6g} < 0 (a reflection)")


def _check_value(kind: str, v: Any, name: str, max_len: int, err: type[WireError]) -> Any:
    if kind == _FLOAT:
        return _check_float(v, name, err)
    if kind == _VEC3:
        return _check_floats(v, name, 3, err)
    if kind == _ROT:
        v = _check_floats(v, name, 9, err)
        _check_rotation(v, name, err)
        return v
    if kind == _TICK:
        return _check_int(v, name, 0, err)
    if kind == _INDEX:
        return _check_int(v, name, 1, err)
    # _TEXT
    if type(v) is not str:
        raise err("bad-type", f"{name}: expected str, got {type(v).__name__}")
    if len(v) > max_len:
        raise err("too-large", f"{name}: {len(v)} characters > {max_len}")
    return v


# ---------------------------------------------------------------------------------------------
# encode / decode


def _plain(kind: str, v: Any, name: str) -> Any:
    """A Python field value made msgpack-plain (arrays -> flat float lists), before checking."""
    try:
        if kind == _VEC3 or kind == _ROT:
            a = np.asarray(v, dtype=np.float64)
            shape = (3,) if kind == _VEC3 else (3, 3)
            if a.shape != shape:
                raise EncodeError("bad-shape", f"{name}: expected shape {shape}, got {a.shape}")
            return a.ravel().tolist()
        if kind == _FLOAT:
            if type(v) is float:
                return v
            if isinstance(v, bool) or not isinstance(v, numbers.Real):
                raise EncodeError("bad-type", f"{name}: expected float, got {type(v).__name__}")
            return float(v)
        if kind == _TICK or kind == _INDEX:
            if isinstance(v, bool | np.bool_):
                raise EncodeError("bad-type", f"{name}: bool is not an int")
            return operator.index(v)
    except (TypeError, ValueError, OverflowError) as exc:
        if isinstance(exc, EncodeError):
            raise
        raise EncodeError("bad-type", f"{name}: {exc}") from None
    return v


def _plain_map(msg: Message) -> dict[str, Any]:
    """The msgpack map of a message, header included; EncodeError if decode would refuse it."""
    cls = type(msg)
    spec = _SCHEMAS.get(cls)
    if spec is None:
        raise TypeError(f"not a wire message: {cls.__name__}")
    fast = _FAST.get(cls)
    out = None if fast is None else fast.plain(msg)
    if out is None:  # a text message, or something to convert or refuse: every field checked
        out = {"schema": SCHEMA_VERSION, "type": cls.TAG}
        for name, kind, max_len in spec:
            out[name] = _check_value(
                kind, _plain(kind, getattr(msg, name), name), name, max_len, EncodeError
            )
    return out


def _frame(out: Any) -> bytes:
    data = add_checksum(msgpack.packb(out, use_bin_type=True))
    if len(data) > MAX_PAYLOAD:
        raise EncodeError("too-large", f"{len(data)} bytes > {MAX_PAYLOAD}")
    return data


def encode(msg: Message) -> bytes:
    """msgpack bytes of a message; EncodeError if the receiver's decode would refuse it."""
    return _frame(_plain_map(msg))


def encode_batch(msgs: Sequence[Message]) -> bytes:
    """One frame carrying 1..MAX_BATCH messages of one type, in order (module docstring,
    "Batches"); EncodeError if :func:`decode_many` would refuse it."""
    if not msgs:
        raise EncodeError("bad-shape", "a batch holds at least one message")
    if len(msgs) > MAX_BATCH:  # the reasons decode_many gives
        raise EncodeError("too-large", f"{len(msgs)} messages > {MAX_BATCH}")
    cls = type(msgs[0])
    if cls not in _SCHEMAS:
        raise TypeError(f"not a wire message: {cls.__name__}")
    bodies = []
    for msg in msgs:
        if type(msg) is not cls:
            raise EncodeError("bad-type", f"a batch of {cls.TAG} holds a {type(msg).__name__}")
        body = _plain_map(msg)
        del body["schema"], body["type"]
        bodies.append(body)
    return _frame({"schema": SCHEMA_VERSION, "type": BATCH_TAG, "of": cls.TAG, "msgs": bodies})


def add_checksum(body: bytes) -> bytes:
    """``body`` followed by its big-endian CRC32: the frame :func:`decode` accepts. encode does
    this; tests use it to put hand-built msgpack maps on the wire."""
    return body + zlib.crc32(body).to_bytes(CHECKSUM_BYTES, "big")


def _is_map_header(b: int) -> bool:
    """fixmap (0x80-0x8f), map 16 (0xde) or map 32 (0xdf): what every message starts with."""
    return 0x80 <= b <= 0x8F or b == 0xDE or b == 0xDF


def strip_checksum(data: bytes) -> bytes:
    """The msgpack body of a frame, without checking the trailer (for tests and tools that take
    valid messages apart; receivers use :func:`decode`)."""
    return bytes(data[:-CHECKSUM_BYTES])


def _array(v: list[float], shape: tuple[int, ...]) -> np.ndarray:
    a = np.array(v, dtype=np.float64)
    a.shape = shape
    a.flags.writeable = False
    return a


def _unframe(data: Any, expected: type | None) -> dict:
    """The checked msgpack map of a frame (size, map header, CRC32, msgpack, schema version)."""
    if expected is not None and expected not in _SCHEMAS:
        raise TypeError(f"expected must be one of {[c.__name__ for c in MESSAGE_TYPES]}")
    if not isinstance(data, bytes | bytearray | memoryview):
        raise DecodeError("malformed", f"payload is {type(data).__name__}, not bytes")
    size = len(data) if not isinstance(data, memoryview) else data.nbytes
    if size > MAX_PAYLOAD:
        raise DecodeError("too-large", f"{size} bytes > {MAX_PAYLOAD}")
    if size <= CHECKSUM_BYTES:
        raise DecodeError("malformed", f"{size} bytes: too short for a message and its checksum")
    if isinstance(data, memoryview):
        data = data.tobytes()
    if not _is_map_header(data[0]):
        raise DecodeError("malformed", f"first byte {data[0]:#04x} does not open a msgpack map")
    body = data[:-CHECKSUM_BYTES]
    crc = int.from_bytes(data[-CHECKSUM_BYTES:], "big")
    if zlib.crc32(body) != crc:
        raise DecodeError("corrupt", f"CRC32 {zlib.crc32(body):08x} of the body, trailer {crc:08x}")
    try:
        d = msgpack.unpackb(body, raw=False, strict_map_key=True)
    except Exception as exc:  # msgpack raises many types (ExtraData, ValueError, StackError...)
        raise DecodeError("malformed", f"not msgpack: {type(exc).__name__}: {exc}") from None
    if type(d) is not dict:
        raise DecodeError("malformed", f"top level is {type(d).__name__}, not a map")
    if "schema" not in d:
        raise DecodeError("missing-field", "schema")
    version = d["schema"]
    if type(version) is not int or version != SCHEMA_VERSION:
        raise DecodeError("unknown-version", f"schema {version!r}, expected {SCHEMA_VERSION}")
    if "type" not in d:
        raise DecodeError("missing-field", "type")
    return d


def _class_of(tag: Any, expected: type | None) -> type:
    cls = _BY_TAG.get(tag) if type(tag) is str else None
    if cls is None:
        raise DecodeError("unknown-type", repr(tag)[:100])
    if expected is not None and cls is not expected:
        raise DecodeError("unexpected-type", f"got {tag}, expected {expected.TAG}")
    return cls


def _check_keys(tag: str, keys: Any, want: frozenset[str]) -> None:
    """DecodeError missing-field / extra-field unless the map of ``tag`` has exactly ``want``."""
    if keys != want:
        missing = want - keys
        if missing:
            raise DecodeError("missing-field", f"{tag}: {', '.join(sorted(missing))}")
        extra = sorted(repr(k)[:40] for k in keys - want)
        raise DecodeError("extra-field", f"{tag}: {', '.join(extra[:5])}")


def _message_of(cls: type, d: dict) -> Message:
    """The message of class ``cls`` whose fields are the map ``d`` (header keys ignored)."""
    _check_keys(cls.TAG, d.keys() - _HEADER, _FIELD_SETS[cls])
    fast = _FAST.get(cls)
    if fast is not None:
        msg = fast.message(d)
        if msg is not None:
            return msg
    kwargs: dict[str, Any] = {}  # something to convert or refuse: field by field, in order
    for name, kind, max_len in _SCHEMAS[cls]:
        v = _check_value(kind, d[name], name, max_len, DecodeError)
        if kind == _VEC3:
            v = _array(v, (3,))
        elif kind == _ROT:
            v = _array(v, (3, 3))
        kwargs[name] = v
    return cls(**kwargs)


def decode(data: bytes, expected: type | None = None) -> Message:
    """The message in ``data``; DecodeError (and never anything else) if it is not valid.

    ``expected``: a message class; a valid message of another type is refused with reason
    "unexpected-type". Passing something that is not a message class is a TypeError.
    A batch is refused ("unexpected-type"): read a key that may carry one with
    :func:`decode_many`.
    """
    d = _unframe(data, expected)
    if d["type"] == BATCH_TAG:
        raise DecodeError("unexpected-type", "a batch: read with decode_many")
    return _message_of(_class_of(d["type"], expected), d)


def decode_many(data: bytes, expected: type | None = None) -> list[Message]:
    """The messages in ``data``, a single message or a batch (:func:`encode_batch`), in order;
    DecodeError (and never anything else) if any of them is not valid: a batch is refused
    whole, so a receiver never acts on part of a frame. A batch's own reasons: ``unknown-type``
    (``of`` not a message tag), ``unexpected-type`` (``of`` not ``expected``), ``missing-field``
    / ``extra-field`` (its keys are not schema, type, of, msgs), ``bad-type`` (``msgs`` not a
    list of maps), ``bad-shape`` (no message), ``too-large`` (more than MAX_BATCH)."""
    d = _unframe(data, expected)
    if d["type"] != BATCH_TAG:
        return [_message_of(_class_of(d["type"], expected), d)]
    _check_keys(BATCH_TAG, d.keys(), _BATCH_KEYS)
    cls = _class_of(d["of"], expected)
    bodies = d["msgs"]
    if type(bodies) is not list:
        raise DecodeError("bad-type", f"{BATCH_TAG}: msgs is {type(bodies).__name__}, not a list")
    if not bodies:
        raise DecodeError("bad-shape", f"{BATCH_TAG}: no message")
    if len(bodies) > MAX_BATCH:
        raise DecodeError("too-large", f"{BATCH_TAG}: {len(bodies)} messages > {MAX_BATCH}")
    out = []
    for i, body in enumerate(bodies):
        if type(body) is not dict:
            raise DecodeError("bad-type", f"{BATCH_TAG}: msgs[{i}] is {type(body).__name__}")
        if body.keys() & _HEADER:
            raise DecodeError("extra-field", f"{BATCH_TAG}: msgs[{i}] has a header")
        out.append(_message_of(cls, body))
    return out


class _FastPath:
    """encode / decode of a message without text fields when every value is already what the
    wire wants (ints, floats, float64 arrays of the right shape, all finite, R a rotation): the
    common case. It only accepts; anything else (an int for a float, a NaN, a bad shape, ...)
    returns None and the field-by-field path converts it or refuses it with its exact reason,
    so both paths give the same bytes, messages and errors.

    Per message class, the two functions are generated once from its schema (as dataclasses
    generates ``__init__``): straight-line code, no loop over field kinds. Decoding, the arrays
    of one message are read-only views of one float64 array (one np.array of all their values
    instead of one per field). Finiteness is one check, ``isfinite(sum(values))``: a NaN or an
    infinity makes the sum non-finite (so does an overflowing sum of finite values, which then
    takes the checking path and passes).
    """

    def __init__(self, cls: type) -> None:
        spec = [(name, kind) for name, kind, _ in _SCHEMAS[cls]]
        ints = [(n, 1 if k == _INDEX else 0) for n, k in spec if k in (_TICK, _INDEX)]
        floats = [n for n, k in spec if k == _FLOAT]
        arrays = [(n, 3 if k == _VEC3 else 9) for n, k in spec if k in (_VEC3, _ROT)]
        rots, offset, views = [], 0, []
        for n, size in arrays:
            view = f"base[{offset}:{offset + size}]"
            views.append(f"{n}={view}.reshape(3, 3)" if size == 9 else f"{n}={view}")
            if size == 9:
                rots.append(f"flat[{offset}:{offset + size}], {n!r}")
            offset += size
        all_floats = " + ".join([f"[{', '.join(floats)}]"] * bool(floats) + ["flat"] * bool(arrays))
        dec = [
            "def message(d):",
            f"    {', '.join(n for n, _ in spec)}, = map(d.__getitem__, NAMES)",
        ]
        for n, lo in ints:
            dec.append(f"    if type({n}) is not int or {n} < {lo}: return None")
        for n in floats:
            dec.append(f"    if type({n}) is not float: return None")
        for n, size in arrays:
            dec.append(f"    if type({n}) is not list or len({n}) != {size}: return None")
        if arrays:
            dec.append(f"    flat = {' + '.join(n for n, _ in arrays)}")
            dec.append("    if set(map(type, flat)) != FLOAT: return None")
        if floats or arrays:
            dec.append(f"    if not isfinite(sum({all_floats})): return None")
        for r in rots:
            dec.append(f"    if not rotation_ok({r}): return None")
        if arrays:
            dec.append("    base = array(flat, dtype=float64)")
            dec.append("    base.flags.writeable = False")
        kw = [f"{n}={n}" for n, _ in ints] + [f"{n}={n}" for n in floats] + views
        dec.append(f"    return cls({', '.join(kw)})")
        enc = [
            "def plain(msg):",
            f"    {', '.join(n for n, _ in spec)}, = [getattr(msg, n) for n in NAMES]",
        ]
        for n, lo in ints:
            enc.append(f"    if type({n}) is not int or {n} < {lo}: return None")
        for n in floats:
            enc.append(f"    if type({n}) is not float: return None")
        for n, size in arrays:
            shape = "(3,)" if size == 3 else "(3, 3)"
            enc.append(f"    if type({n}) is not ndarray or {n}.dtype != float64: return None")
            enc.append(f"    if {n}.shape != {shape}: return None")
            enc.append(f"    {n} = {n}.ravel().tolist()")
        if arrays:
            enc.append(f"    flat = {' + '.join(n for n, _ in arrays)}")
        if floats or arrays:
            enc.append(f"    if not isfinite(sum({all_floats})): return None")
        for r in rots:
            enc.append(f"    if not rotation_ok({r}): return None")
        fields = ", ".join(f"{n!r}: {n}" for n, _ in spec)
        enc.append(f"    return {{'schema': {SCHEMA_VERSION}, 'type': {cls.TAG!r}, {fields}}}")
        env = {
            "NAMES": tuple(n for n, _ in spec),
            "FLOAT": {float},
            "cls": cls,
            "isfinite": math.isfinite,
            "rotation_ok": _rotation_ok,
            "array": np.array,
            "float64": np.float64,
            "ndarray": np.ndarray,
        }
        self.source = "\n".join(dec) + "\n\n" + "\n".join(enc)  # to read: print(_FAST[cls].source)
        exec(self.source, env)  # noqa: S102 -- generated from our own schema only
        self.message: Callable[[dict], Any | None] = env["message"]
        self.plain: Callable[[Any], dict[str, Any] | None] = env["plain"]


def _rotation_ok(r: list[float], name: str) -> bool:
    try:
        _check_rotation(r, name, DecodeError)
    except DecodeError:
        return False
    return True


# the fast path of every message without text fields
_FAST: dict[type, _FastPath] = {
    cls: _FastPath(cls)
    for cls in MESSAGE_TYPES
    if all(kind != _TEXT for _, kind, _ in _SCHEMAS[cls])
}


def messages_equal(a: Any, b: Any) -> bool:
    """True if a and b are messages of the same type with bit-identical fields."""
    if type(a) is not type(b) or type(a) not in _SCHEMAS:
        return False
    for name, kind, _ in _SCHEMAS[type(a)]:
        x, y = getattr(a, name), getattr(b, name)
        if kind in (_VEC3, _ROT) or kind == _FLOAT:
            x = np.asarray(x, dtype=np.float64)
            y = np.asarray(y, dtype=np.float64)
            if x.shape != y.shape or x.tobytes() != y.tobytes():
                return False
        elif type(x) is not type(y) or x != y:
            return False
    return True


# ---------------------------------------------------------------------------------------------
# Receiver-side guard

WRONG_SENDER = "wrong-sender"
DUPLICATE = "duplicate"
OUT_OF_ORDER = "out-of-order"
STALE = "stale"
GUARD_REASONS = (WRONG_SENDER, DUPLICATE, OUT_OF_ORDER, STALE)


@dataclass(slots=True, kw_only=True)
class LinkGuard:
    """Accepts the decoded messages of one link, in tick order, from one sender.

    ``sender``: the expected ``msg.j`` (None: the message type carries no sender, e.g.
    LeaderCmdMsg). ``max_age_ticks``: a message with ``now_tick - msg.tick > max_age_ticks`` is
    stale. State (mutated by :meth:`accept`): ``last_tick`` of the last accepted message,
    ``accepted`` count and ``refused`` counts per reason.
    """

    sender: int | None
    max_age_ticks: int
    last_tick: int | None = None
    accepted: int = 0
    refused: dict[str, int] = field(default_factory=dict)

    def accept(self, msg: Any, now_tick: int) -> str | None:
        """None if msg is accepted (and becomes the latest), else the refusal reason."""
        reason = self.check(msg, now_tick)
        if reason is None:
            self.last_tick = msg.tick
            self.accepted += 1
        else:
            self.refused[reason] = self.refused.get(reason, 0) + 1
        return reason

    def check(self, msg: Any, now_tick: int) -> str | None:
        """The refusal reason :meth:`accept` would give, without changing any state."""
        if getattr(msg, "j", None) != self.sender:
            return WRONG_SENDER
        tick = msg.tick
        if self.last_tick is not None:
            if tick == self.last_tick:
                return DUPLICATE
            if tick < self.last_tick:
                return OUT_OF_ORDER
        if now_tick - tick > self.max_age_ticks:
            return STALE
        return None

    def age(self, now_tick: int) -> int | None:
        """Ticks since the last accepted message's tick (None if nothing accepted yet)."""
        return None if self.last_tick is None else now_tick - self.last_tick


# ---------------------------------------------------------------------------------------------


def _sample_vnf() -> VnfMsg:
    c, s = math.cos(0.3), math.sin(0.3)
    return VnfMsg(
        j=3,
        tick=12345,
        t=123.45,
        p=np.array([100.0, -20.5, -50.25]),
        R=np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]),
        s=15.0,
        s_dot=0.01,
        w=np.array([0.01, -0.02, 0.3]),
        w_dot=np.array([1e-3, 2e-3, -3e-3]),
        s_ddot=-0.5,
        u_LI=0.02,
        theta=-0.001,
    )


def bench(number: int = 20000) -> dict[str, float]:
    """Microseconds per encode, decode and round trip of a VnfMsg (printed and returned)."""
    import timeit

    msg = _sample_vnf()
    data = encode(msg)
    out = {}
    for label, fn in (
        ("encode", lambda: encode(msg)),
        ("decode", lambda: decode(data, VnfMsg)),
        ("round trip", lambda: decode(encode(msg), VnfMsg)),
    ):
        best = min(timeit.repeat(fn, number=number, repeat=5)) / number * 1e6
        out[label] = best
        print(f"VnfMsg {label:10s}: {best:6.2f} us  ({len(data)} bytes)")
    return out


if __name__ == "__main__":
    bench()
