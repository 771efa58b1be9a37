"""Wire messages: the only interface between the platoon's roles (agent, world, leader, monitor).

Every message is a frozen dataclass; :func:`encode` turns it into a msgpack map
``{"schema": SCHEMA_VERSION, "type": <tag>, <field>: <value>, ...}`` followed by a 4-byte
integrity check, the big-endian CRC32 (zlib.crc32) of that msgpack body, and :func:`decode`
turns bytes back into the message, verifying the checksum first and then validating everything
on the way. Arrays travel as flat lists of float64 (row-major) and come back as read-only
float64 numpy arrays of the right shape; msgpack keeps float64 exactly, so a round trip is
bit-identical (``-0.0`` included).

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
    out-of-range     negative tick or above MAX_TICK, sender index j < 1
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

Each field declares its kind (index, tick, float, vec3, rot, text) in its dataclass metadata;
the checking path validates a message field by field from these kinds and gives the exact
reason of a refusal. The common case, a message without text whose values are already what the
wire wants, takes the fast path instead: one written-out encode / decode pair per message type
(:class:`_FastPath`) that only accepts, and leaves anything else to the checking path.

The receiver-side checks after decoding (expected sender, tick order, staleness) are
:class:`platoon.common.link_guard.LinkGuard`.
"""

from __future__ import annotations

import math
import numbers
import operator
import zlib
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, fields
from typing import TYPE_CHECKING, Any, ClassVar, get_args

import msgpack
import numpy as np
from platoon.common.sizes import MAX_PAYLOAD

if TYPE_CHECKING:
    from platoon.model.states import AirframeMeasurement

SCHEMA_VERSION = 1
CHECKSUM_BYTES = 4  # the CRC32 trailer
ROTATION_TOL = 1e-6  # max |(R^T R - I)_ik| accepted for a rotation
MAX_SHORT_TEXT = 256  # characters in EventMsg.source / .kind
MAX_LONG_TEXT = 4096  # characters in EventMsg.detail
BATCH_TAG = "batch"  # the type of a frame of several messages (encode_batch)
MAX_BATCH = 64  # messages in one batch
MAX_TICK = 10**8  # the largest tick on the wire: 11.6 days at 100 Hz, beyond any run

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


def _wire(kind: str, max_len: int = 0) -> Any:
    """A message field of this kind (``max_len``: a text's characters at most)."""
    return field(metadata={"wire": kind, "max_len": max_len})


# ---------------------------------------------------------------------------------------------
# Messages


@dataclass(frozen=True, slots=True, kw_only=True, eq=False)
class VnfMsg:
    """State of VNF j at a tick and its tick rates: what follower j+1 needs (Sec. II, (16)-(18)).

    eq=False: numpy fields make ``==`` ambiguous; compare with :func:`messages_equal`.
    """

    TAG: ClassVar[str] = "vnf"
    j: int = _wire(_INDEX)  # sender: VNF / agent index, 1 = head
    tick: int = _wire(_TICK)
    t: float = _wire(_FLOAT)  # simulation time [s]
    p: np.ndarray = _wire(_VEC3)  # p_N, VNF position in {O} [m]
    R: np.ndarray = _wire(_ROT)  # R_N, VNF attitude (body -> {O})
    s: float = _wire(_FLOAT)  # forward speed [m/s], v_N = s e1
    s_dot: float = _wire(_FLOAT)  # [m/s^2]
    w: np.ndarray = _wire(_VEC3)  # omega_N, VNF body rate [rad/s]
    w_dot: np.ndarray = _wire(_VEC3)  # its rate this tick [rad/s^2]
    s_ddot: float = _wire(_FLOAT)  # forward jerk this tick [m/s^3]
    u_LI: float = _wire(_FLOAT)  # roll-law state u_LI^ref of (11) [rad/s]
    theta: float = _wire(_FLOAT)  # filtered bank-angle error of (12) [rad]


@dataclass(frozen=True, slots=True, kw_only=True, eq=False)
class UavStateMsg:
    """World -> agent j: the measured state of UAV j at a tick (Sec. IV assumes all measured)."""

    TAG: ClassVar[str] = "uav_state"
    j: int = _wire(_INDEX)  # UAV index
    tick: int = _wire(_TICK)
    t: float = _wire(_FLOAT)  # simulation time [s]
    p: np.ndarray = _wire(_VEC3)  # p_B, UAV position in {O} [m]
    R: np.ndarray = _wire(_ROT)  # R_B, UAV attitude (body -> {O})
    p_dot: np.ndarray = _wire(_VEC3)  # inertial velocity [m/s]
    p_ddot: np.ndarray = _wire(_VEC3)  # inertial acceleration (accelerometer) [m/s^2]
    f_t: float = _wire(_FLOAT)  # thrust along body e1 [N]
    v_w: np.ndarray = _wire(_VEC3)  # wind velocity in {O} [m/s]
    v_w_dot: np.ndarray = _wire(_VEC3)  # its rate [m/s^2]


def state_messages(meas: AirframeMeasurement, tick: int, t: float) -> list[UavStateMsg]:
    """The world's UavStateMsg j = 1..N of a tick: the measurement of every airframe."""
    return [
        UavStateMsg(
            j=i + 1,
            tick=tick,
            t=t,
            p=meas.p[i],
            R=meas.R[i],
            p_dot=meas.p_dot[i],
            p_ddot=meas.p_ddot[i],
            f_t=float(meas.f_t[i]),
            v_w=meas.v_w[i],
            v_w_dot=meas.v_w_dot[i],
        )
        for i in range(len(meas.p))
    ]


@dataclass(frozen=True, slots=True, kw_only=True, eq=False)
class UavCmdMsg:
    """Agent j -> world: the control inputs of UAV j for a tick."""

    TAG: ClassVar[str] = "uav_cmd"
    j: int = _wire(_INDEX)  # UAV index (sender agent)
    tick: int = _wire(_TICK)
    f_t_dot: float = _wire(_FLOAT)  # thrust rate [N/s]
    omega_B: np.ndarray = _wire(_VEC3)  # body rate command [rad/s]


@dataclass(frozen=True, slots=True, kw_only=True, eq=False)
class LeaderCmdMsg:
    """Leader -> agent 1: the 3-DOF operator input u_user and its time derivative."""

    TAG: ClassVar[str] = "leader_cmd"
    tick: int = _wire(_TICK)
    t: float = _wire(_FLOAT)  # simulation time [s]
    u: np.ndarray = _wire(_VEC3)  # u_user = (u1, u2, u3)
    u_dot: np.ndarray = _wire(_VEC3)  # its rate [1/s]


@dataclass(frozen=True, slots=True, kw_only=True, eq=False)
class EventMsg:
    """Something the monitor should know: a fault, a deadline miss, a restart, a refusal."""

    TAG: ClassVar[str] = "event"
    tick: int = _wire(_TICK)
    t: float = _wire(_FLOAT)  # simulation time [s]
    source: str = _wire(_TEXT, MAX_SHORT_TEXT)  # role that saw it, e.g. "agent/7"
    kind: str = _wire(_TEXT, MAX_SHORT_TEXT)  # e.g. "deadline-miss", "refused", "restart"
    detail: str = _wire(_TEXT, MAX_LONG_TEXT)  # free text


@dataclass(frozen=True, slots=True, kw_only=True, eq=False)
class TickMsg:
    """World -> leader (and monitors): the announcement that tick k has started (its UAV states
    are published alongside). Key: ``platoon/<run>/world/tick`` (common.roles.world_tick_key)."""

    TAG: ClassVar[str] = "tick"
    tick: int = _wire(_TICK)
    t: float = _wire(_FLOAT)  # simulation time k dt [s]


Message = VnfMsg | UavStateMsg | UavCmdMsg | LeaderCmdMsg | EventMsg | TickMsg
MESSAGE_TYPES: tuple[type[Message], ...] = get_args(Message)

# per class: tuple of (name, kind, max_len); per tag: the class
_SCHEMAS: dict[type[Message], tuple[tuple[str, str, int], ...]] = {
    cls: tuple((f.name, f.metadata["wire"], f.metadata["max_len"]) for f in fields(cls))
    for cls in MESSAGE_TYPES
}
_BY_TAG: dict[str, type[Message]] = {cls.TAG: cls for cls in MESSAGE_TYPES}
_FIELD_SETS: dict[type[Message], frozenset[str]] = {
    cls: frozenset(name for name, _, _ in spec) for cls, spec in _SCHEMAS.items()
}
_HEADER = frozenset({"schema", "type"})
_MESSAGE_KEYS = {cls: keys | _HEADER for cls, keys in _FIELD_SETS.items()}  # a whole message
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


def _is_rotation(r: list[float]) -> bool:
    """True if R, given row-major as 9 floats, is a rotation: max |(R^T R - I)_ik| <=
    ROTATION_TOL and det R >= 0."""
    a, b, c, d, e, f, g, h, i = r
    tol = ROTATION_TOL
    return (
        abs(a * a + d * d + g * g - 1.0) <= tol
        and abs(b * b + e * e + h * h - 1.0) <= tol
        and abs(c * c + f * f + i * i - 1.0) <= tol
        and abs(a * b + d * e + g * h) <= tol
        and abs(a * c + d * f + g * i) <= tol
        and abs(b * c + e * f + h * i) <= tol
        and not a * (e * i - f * h) - b * (d * i - f * g) + c * (d * h - e * g) < 0.0
    )


def _rotation_fault(r: list[float]) -> str:
    """What is wrong with R (row-major, 9 floats), which :func:`_is_rotation` refused."""
    a, b, c, d, e, f, g, h, i = r  # floats, not numpy: a hostile 1e308 gives inf, no warning
    dev = max(
        abs(a * a + d * d + g * g - 1.0),
        abs(b * b + e * e + h * h - 1.0),
        abs(c * c + f * f + i * i - 1.0),
        abs(a * b + d * e + g * h),
        abs(a * c + d * f + g * i),
        abs(b * c + e * f + h * i),
    )
    det = a * (e * i - f * h) - b * (d * i - f * g) + c * (d * h - e * g)
    return (
        f"max|R^T R - I| = {dev:.3g} (wanted <= {ROTATION_TOL:g}), det R = {det:.6g} (wanted >= 0)"
    )


def _check_value(kind: str, v: Any, name: str, max_len: int, err: type[WireError]) -> Any:
    if kind == _FLOAT:
        return _check_float(v, name, err)
    if kind == _VEC3:
        return _check_floats(v, name, 3, err)
    if kind == _ROT:
        v = _check_floats(v, name, 9, err)
        if not _is_rotation(v):
            raise err("not-rotation", f"{name}: {_rotation_fault(v)}")
        return v
    if kind == _TICK:
        v = _check_int(v, name, 0, err)
        if v > MAX_TICK:
            raise err("out-of-range", f"{name}: {v} > {MAX_TICK}")
        return v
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
    fast = _FAST.get(cls)
    if fast is not None:
        out = fast.plain(msg)
        if out is not None:
            return out
    spec = _SCHEMAS.get(cls)
    if spec is None:
        raise TypeError(f"not a wire message: {cls.__name__}")
    out = {"schema": SCHEMA_VERSION, "type": cls.TAG}  # every field checked, in order
    for name, kind, max_len in spec:
        v = getattr(msg, name)
        if kind != _TEXT:  # text is already plain
            v = _plain(kind, v, name)
        out[name] = _check_value(kind, v, name, max_len, EncodeError)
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


def _payload_bytes(data: Any) -> bytes | bytearray:
    """A payload that is not a bytes object as bytes or bytearray; DecodeError "malformed" if
    it is not bytes-like, "too-large" for a memoryview above MAX_PAYLOAD (refused uncopied)."""
    if isinstance(data, bytes | bytearray):
        return data
    if not isinstance(data, memoryview):
        raise DecodeError("malformed", f"payload is {type(data).__name__}, not bytes")
    if data.nbytes > MAX_PAYLOAD:
        raise DecodeError("too-large", f"{data.nbytes} bytes > {MAX_PAYLOAD}")
    return data.tobytes()


def _unframe(data: Any, expected: type[Message] | None) -> dict:
    """The checked msgpack map of a frame (size, map header, CRC32, msgpack, schema version)."""
    if expected is not None and expected not in _SCHEMAS:
        raise TypeError(f"expected must be one of {[c.__name__ for c in MESSAGE_TYPES]}")
    if type(data) is not bytes:  # one type check for the common case
        data = _payload_bytes(data)
    size = len(data)
    if size > MAX_PAYLOAD:
        raise DecodeError("too-large", f"{size} bytes > {MAX_PAYLOAD}")
    if size <= CHECKSUM_BYTES:
        raise DecodeError("malformed", f"{size} bytes: too short for a message and its checksum")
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


def _class_of(tag: Any, expected: type[Message] | None) -> type[Message]:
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


def _message_of(cls: type[Message], d: dict, keys: frozenset[str]) -> Message:
    """The message of class ``cls`` whose fields are the map ``d``, whose keys must be ``keys``:
    the fields, and the header if ``d`` is a whole message (not one of a batch)."""
    if d.keys() != keys:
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
            v = _frozen(v)
        elif kind == _ROT:
            v = _frozen(v).reshape(_M33)
        kwargs[name] = v
    return cls(**kwargs)


def decode(data: bytes, expected: type[Message] | None = None) -> Message:
    """The message in ``data``; DecodeError (and never anything else) if it is not valid.

    ``expected``: a message class; a valid message of another type is refused with reason
    "unexpected-type". Passing something that is not a message class is a TypeError.
    A batch is refused ("unexpected-type"): read a key that may carry one with
    :func:`decode_many`.
    """
    d = _unframe(data, expected)
    if d["type"] == BATCH_TAG:
        raise DecodeError("unexpected-type", "a batch: read with decode_many")
    cls = _class_of(d["type"], expected)
    return _message_of(cls, d, _MESSAGE_KEYS[cls])


def decode_many(data: bytes, expected: type[Message] | None = None) -> list[Message]:
    """The messages in ``data``, a single message or a batch (:func:`encode_batch`), in order;
    DecodeError (and never anything else) if any of them is not valid: a batch is refused
    whole, so a receiver never acts on part of a frame. A batch's own reasons: ``unknown-type``
    (``of`` not a message tag), ``unexpected-type`` (``of`` not ``expected``), ``missing-field``
    / ``extra-field`` (its keys are not schema, type, of, msgs), ``bad-type`` (``msgs`` not a
    list of maps), ``bad-shape`` (no message), ``too-large`` (more than MAX_BATCH)."""
    d = _unframe(data, expected)
    if d["type"] != BATCH_TAG:
        cls = _class_of(d["type"], expected)
        return [_message_of(cls, d, _MESSAGE_KEYS[cls])]
    _check_keys(BATCH_TAG, d.keys(), _BATCH_KEYS)
    cls = _class_of(d["of"], expected)
    bodies = d["msgs"]
    if type(bodies) is not list:
        raise DecodeError("bad-type", f"{BATCH_TAG}: msgs is {type(bodies).__name__}, not a list")
    if not bodies:
        raise DecodeError("bad-shape", f"{BATCH_TAG}: no message")
    if len(bodies) > MAX_BATCH:
        raise DecodeError("too-large", f"{BATCH_TAG}: {len(bodies)} messages > {MAX_BATCH}")
    out, fields = [], _FIELD_SETS[cls]
    for i, body in enumerate(bodies):
        if type(body) is not dict:
            raise DecodeError("bad-type", f"{BATCH_TAG}: msgs[{i}] is {type(body).__name__}")
        if body.keys() & _HEADER:
            raise DecodeError("extra-field", f"{BATCH_TAG}: msgs[{i}] has a header")
        out.append(_message_of(cls, body, fields))
    return out


# ---------------------------------------------------------------------------------------------
# The fast path: an encode / decode pair per message type without text fields


@dataclass(frozen=True, slots=True)
class _FastPath:
    """encode / decode of a message when every value is already what the wire wants (ints in
    range, floats, float64 arrays of the right shape, all finite, R a rotation): the common
    case. Both functions only accept; anything else (an int for a float, a NaN, a bad shape, ...)
    returns None and the checking path (:func:`_check_value`, field by field) converts it or
    refuses it with its exact reason, so both paths give the same bytes, messages and errors.

    Straight-line code, one pair per message type: on the hot path a loop over the schema or a
    helper call per check costs more than the checks. Finiteness is one check,
    ``isfinite(sum(values))``: a NaN or an infinity makes the sum non-finite (so does an
    overflowing sum of finite values, which then takes the checking path and passes). Decoding,
    the arrays of one message are read-only views of one float64 array (one np.array of all
    their values instead of one per field).
    """

    plain: Callable[[Any], dict[str, Any] | None]  # the msgpack map of a message, header included
    message: Callable[[dict], Message | None]  # the message of a msgpack map (keys checked)


_F64 = np.dtype(np.float64)
_FLOAT_ONLY = {float}
_NDARRAY_ONLY = {np.ndarray}
_V3 = (3,)
_M33 = (3, 3)


def _frozen(values: list[float]) -> np.ndarray:
    a = np.array(values, dtype=np.float64)
    a.flags.writeable = False
    return a


def _vnf_plain(m: VnfMsg) -> dict[str, Any] | None:
    j, tick, t, p, R, s, s_dot = m.j, m.tick, m.t, m.p, m.R, m.s, m.s_dot
    w, w_dot, s_ddot, u_LI, theta = m.w, m.w_dot, m.s_ddot, m.u_LI, m.theta
    if type(j) is not int or j < 1 or type(tick) is not int or not 0 <= tick <= MAX_TICK:
        return None
    scalars = [t, s, s_dot, s_ddot, u_LI, theta]
    if set(map(type, scalars)) != _FLOAT_ONLY:
        return None
    if {type(p), type(R), type(w), type(w_dot)} != _NDARRAY_ONLY:
        return None
    if p.dtype != _F64 or R.dtype != _F64 or w.dtype != _F64 or w_dot.dtype != _F64:
        return None
    if (p.shape, R.shape, w.shape, w_dot.shape) != (_V3, _M33, _V3, _V3):
        return None
    p_, R_, w_, w_dot_ = p.tolist(), R.ravel().tolist(), w.tolist(), w_dot.tolist()
    if not math.isfinite(sum(scalars + p_ + R_ + w_ + w_dot_)) or not _is_rotation(R_):
        return None
    return {
        "schema": SCHEMA_VERSION,
        "type": VnfMsg.TAG,
        "j": j,
        "tick": tick,
        "t": t,
        "p": p_,
        "R": R_,
        "s": s,
        "s_dot": s_dot,
        "w": w_,
        "w_dot": w_dot_,
        "s_ddot": s_ddot,
        "u_LI": u_LI,
        "theta": theta,
    }


def _vnf_message(d: dict) -> VnfMsg | None:
    j, tick, t, p, R, s, s_dot = d["j"], d["tick"], d["t"], d["p"], d["R"], d["s"], d["s_dot"]
    w, w_dot, s_ddot, u_LI, theta = d["w"], d["w_dot"], d["s_ddot"], d["u_LI"], d["theta"]
    if type(j) is not int or j < 1 or type(tick) is not int or not 0 <= tick <= MAX_TICK:
        return None
    if type(p) is not list or type(R) is not list or type(w) is not list or type(w_dot) is not list:
        return None
    if len(p) != 3 or len(R) != 9 or len(w) != 3 or len(w_dot) != 3:
        return None
    values = [t, s, s_dot, s_ddot, u_LI, theta] + p + R + w + w_dot
    if set(map(type, values)) != _FLOAT_ONLY or not math.isfinite(sum(values)):
        return None
    if not _is_rotation(R):
        return None
    a = _frozen(values[6:])
    return VnfMsg(
        j=j,
        tick=tick,
        t=t,
        p=a[0:3],
        R=a[3:12].reshape(_M33),
        s=s,
        s_dot=s_dot,
        w=a[12:15],
        w_dot=a[15:18],
        s_ddot=s_ddot,
        u_LI=u_LI,
        theta=theta,
    )


def _uav_state_plain(m: UavStateMsg) -> dict[str, Any] | None:
    j, tick, t, p, R, p_dot, p_ddot = m.j, m.tick, m.t, m.p, m.R, m.p_dot, m.p_ddot
    f_t, v_w, v_w_dot = m.f_t, m.v_w, m.v_w_dot
    if type(j) is not int or j < 1 or type(tick) is not int or not 0 <= tick <= MAX_TICK:
        return None
    if type(t) is not float or type(f_t) is not float:
        return None
    if {type(p), type(R), type(p_dot), type(p_ddot), type(v_w), type(v_w_dot)} != _NDARRAY_ONLY:
        return None
    if p.dtype != _F64 or R.dtype != _F64 or p_dot.dtype != _F64 or p_ddot.dtype != _F64:
        return None
    if v_w.dtype != _F64 or v_w_dot.dtype != _F64:
        return None
    if (p.shape, R.shape, p_dot.shape, p_ddot.shape) != (_V3, _M33, _V3, _V3):
        return None
    if v_w.shape != _V3 or v_w_dot.shape != _V3:
        return None
    p_, R_, p_dot_, p_ddot_ = p.tolist(), R.ravel().tolist(), p_dot.tolist(), p_ddot.tolist()
    v_w_, v_w_dot_ = v_w.tolist(), v_w_dot.tolist()
    if not math.isfinite(sum([t, f_t] + p_ + R_ + p_dot_ + p_ddot_ + v_w_ + v_w_dot_)):
        return None
    if not _is_rotation(R_):
        return None
    return {
        "schema": SCHEMA_VERSION,
        "type": UavStateMsg.TAG,
        "j": j,
        "tick": tick,
        "t": t,
        "p": p_,
        "R": R_,
        "p_dot": p_dot_,
        "p_ddot": p_ddot_,
        "f_t": f_t,
        "v_w": v_w_,
        "v_w_dot": v_w_dot_,
    }


def _uav_state_message(d: dict) -> UavStateMsg | None:
    j, tick, t, p, R = d["j"], d["tick"], d["t"], d["p"], d["R"]
    p_dot, p_ddot, f_t, v_w, v_w_dot = d["p_dot"], d["p_ddot"], d["f_t"], d["v_w"], d["v_w_dot"]
    if type(j) is not int or j < 1 or type(tick) is not int or not 0 <= tick <= MAX_TICK:
        return None
    if type(p) is not list or type(R) is not list or type(p_dot) is not list:
        return None
    if type(p_ddot) is not list or type(v_w) is not list or type(v_w_dot) is not list:
        return None
    if (len(p), len(R), len(p_dot), len(p_ddot), len(v_w), len(v_w_dot)) != (3, 9, 3, 3, 3, 3):
        return None
    values = [t, f_t] + p + R + p_dot + p_ddot + v_w + v_w_dot
    if set(map(type, values)) != _FLOAT_ONLY or not math.isfinite(sum(values)):
        return None
    if not _is_rotation(R):
        return None
    a = _frozen(values[2:])
    return UavStateMsg(
        j=j,
        tick=tick,
        t=t,
        p=a[0:3],
        R=a[3:12].reshape(_M33),
        p_dot=a[12:15],
        p_ddot=a[15:18],
        f_t=f_t,
        v_w=a[18:21],
        v_w_dot=a[21:24],
    )


def _uav_cmd_plain(m: UavCmdMsg) -> dict[str, Any] | None:
    j, tick, f_t_dot, omega_B = m.j, m.tick, m.f_t_dot, m.omega_B
    if type(j) is not int or j < 1 or type(tick) is not int or not 0 <= tick <= MAX_TICK:
        return None
    if type(f_t_dot) is not float or type(omega_B) is not np.ndarray:
        return None
    if omega_B.dtype != _F64 or omega_B.shape != _V3:
        return None
    omega_B_ = omega_B.tolist()
    if not math.isfinite(sum(omega_B_, f_t_dot)):
        return None
    return {
        "schema": SCHEMA_VERSION,
        "type": UavCmdMsg.TAG,
        "j": j,
        "tick": tick,
        "f_t_dot": f_t_dot,
        "omega_B": omega_B_,
    }


def _uav_cmd_message(d: dict) -> UavCmdMsg | None:
    j, tick, f_t_dot, omega_B = d["j"], d["tick"], d["f_t_dot"], d["omega_B"]
    if type(j) is not int or j < 1 or type(tick) is not int or not 0 <= tick <= MAX_TICK:
        return None
    if type(f_t_dot) is not float or type(omega_B) is not list or len(omega_B) != 3:
        return None
    if set(map(type, omega_B)) != _FLOAT_ONLY or not math.isfinite(sum(omega_B, f_t_dot)):
        return None
    return UavCmdMsg(j=j, tick=tick, f_t_dot=f_t_dot, omega_B=_frozen(omega_B))


def _leader_cmd_plain(m: LeaderCmdMsg) -> dict[str, Any] | None:
    tick, t, u, u_dot = m.tick, m.t, m.u, m.u_dot
    if type(tick) is not int or not 0 <= tick <= MAX_TICK or type(t) is not float:
        return None
    if type(u) is not np.ndarray or type(u_dot) is not np.ndarray:
        return None
    if u.dtype != _F64 or u_dot.dtype != _F64 or u.shape != _V3 or u_dot.shape != _V3:
        return None
    u_, u_dot_ = u.tolist(), u_dot.tolist()
    if not math.isfinite(sum(u_ + u_dot_, t)):
        return None
    return {
        "schema": SCHEMA_VERSION,
        "type": LeaderCmdMsg.TAG,
        "tick": tick,
        "t": t,
        "u": u_,
        "u_dot": u_dot_,
    }


def _leader_cmd_message(d: dict) -> LeaderCmdMsg | None:
    tick, t, u, u_dot = d["tick"], d["t"], d["u"], d["u_dot"]
    if type(tick) is not int or not 0 <= tick <= MAX_TICK:
        return None
    if type(u) is not list or type(u_dot) is not list or len(u) != 3 or len(u_dot) != 3:
        return None
    values = [t] + u + u_dot
    if set(map(type, values)) != _FLOAT_ONLY or not math.isfinite(sum(values)):
        return None
    a = _frozen(values[1:])
    return LeaderCmdMsg(tick=tick, t=t, u=a[0:3], u_dot=a[3:6])


def _tick_plain(m: TickMsg) -> dict[str, Any] | None:
    tick, t = m.tick, m.t
    if type(tick) is not int or not 0 <= tick <= MAX_TICK:
        return None
    if type(t) is not float or not math.isfinite(t):
        return None
    return {"schema": SCHEMA_VERSION, "type": TickMsg.TAG, "tick": tick, "t": t}


def _tick_message(d: dict) -> TickMsg | None:
    tick, t = d["tick"], d["t"]
    if type(tick) is not int or not 0 <= tick <= MAX_TICK:
        return None
    if type(t) is not float or not math.isfinite(t):
        return None
    return TickMsg(tick=tick, t=t)


# the fast path of every message without text fields
_FAST: dict[type[Message], _FastPath] = {
    VnfMsg: _FastPath(plain=_vnf_plain, message=_vnf_message),
    UavStateMsg: _FastPath(plain=_uav_state_plain, message=_uav_state_message),
    UavCmdMsg: _FastPath(plain=_uav_cmd_plain, message=_uav_cmd_message),
    LeaderCmdMsg: _FastPath(plain=_leader_cmd_plain, message=_leader_cmd_message),
    TickMsg: _FastPath(plain=_tick_plain, message=_tick_message),
}


# ---------------------------------------------------------------------------------------------
# Physical bounds: values no airframe, VNF or operator could produce. They are checked by the
# receivers (common.link_guard.LinkGuard), not by encode: a sender's own diverging state still
# goes out and is judged downstream. Each bound is far outside any flight of the scenarios
# (15 m/s cruise, body rates below 2 rad/s), so only a fault or a forgery reaches one.

MAX_POSITION = 1.0e6  # |p| component [m]: 1000 km from the origin
MAX_SPEED = 1.0e3  # |velocity| component, VNF speed s [m/s]: Mach 3
MAX_ACCEL = 1.0e4  # |acceleration| component, s_dot [m/s^2]: 1000 g
MAX_JERK = 1.0e6  # |s_ddot| [m/s^3]
MAX_RATE = 1.0e2  # |body rate| component, omega_B, omega_N [rad/s]
MAX_RATE_DOT = 1.0e5  # |w_dot| component [rad/s^2]
MAX_ANGLE = 1.0e2  # |u_LI|, |theta| [rad/s, rad]
MAX_THRUST = 1.0e5  # |f_t| [N]
MAX_THRUST_DOT = 1.0e7  # |f_t_dot| [N/s]
MAX_WIND = 2.0e2  # |v_w| component [m/s]
MAX_OPERATOR = 1.0e2  # |u_user| component (eta-scaled: 100 m/s^2, 100 rad/s)
MAX_OPERATOR_DOT = 1.0e6  # |u_user_dot| component [1/s]: a full step within a tick, x100
MAX_TIME = MAX_TICK * 1.0  # |t| [s]: MAX_TICK ticks of 1 s


def _over(bound: float, name: str, *values: Any) -> str | None:
    """``"<name>: |v| > bound"`` for the first value (a float or a numpy array) beyond bound."""
    for v in values:
        m = max(map(abs, v.tolist())) if type(v) is np.ndarray else abs(v)
        if m > bound:
            return f"{name}: |{m:.6g}| > {bound:g}"
    return None


def implausible(msg: Message) -> str | None:
    """Why a decoded message holds a value outside the physical bounds above (``"<field>:
    |value| > bound"``), or None if every value is within them."""
    if isinstance(msg, VnfMsg):
        return (
            _over(MAX_TIME, "t", msg.t)
            or _over(MAX_POSITION, "p", msg.p)
            or _over(MAX_SPEED, "s", msg.s)
            or _over(MAX_ACCEL, "s_dot", msg.s_dot)
            or _over(MAX_JERK, "s_ddot", msg.s_ddot)
            or _over(MAX_RATE, "w", msg.w)
            or _over(MAX_RATE_DOT, "w_dot", msg.w_dot)
            or _over(MAX_ANGLE, "u_LI/theta", msg.u_LI, msg.theta)
        )
    if isinstance(msg, UavStateMsg):
        return (
            _over(MAX_TIME, "t", msg.t)
            or _over(MAX_POSITION, "p", msg.p)
            or _over(MAX_SPEED, "p_dot", msg.p_dot)
            or _over(MAX_ACCEL, "p_ddot", msg.p_ddot)
            or _over(MAX_THRUST, "f_t", msg.f_t)
            or _over(MAX_WIND, "v_w", msg.v_w)
            or _over(MAX_ACCEL, "v_w_dot", msg.v_w_dot)
        )
    if isinstance(msg, UavCmdMsg):
        return _over(MAX_THRUST_DOT, "f_t_dot", msg.f_t_dot) or _over(
            MAX_RATE, "omega_B", msg.omega_B
        )
    if isinstance(msg, LeaderCmdMsg):
        return (
            _over(MAX_TIME, "t", msg.t)
            or _over(MAX_OPERATOR, "u", msg.u)
            or _over(MAX_OPERATOR_DOT, "u_dot", msg.u_dot)
        )
    if isinstance(msg, TickMsg):
        return _over(MAX_TIME, "t", msg.t)
    return None


def messages_equal(a: Any, b: Any) -> bool:
    """True if a and b are messages of the same type with bit-identical fields."""
    if type(a) is not type(b) or type(a) not in _SCHEMAS:
        return False
    for name, kind, _ in _SCHEMAS[type(a)]:
        x, y = getattr(a, name), getattr(b, name)
        if kind in (_VEC3, _ROT, _FLOAT):
            x = np.asarray(x, dtype=np.float64)
            y = np.asarray(y, dtype=np.float64)
            if x.shape != y.shape or x.tobytes() != y.tobytes():
                return False
        elif type(x) is not type(y) or x != y:
            return False
    return True
