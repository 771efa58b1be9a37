"""Keyboard teleoperation in a terminal: key codes -> the stick targets of u_user (pure), and the
terminal reader (a thin shell over termios).

Keys (case-insensitive letters):

    Left  / a    yaw left     u2 = +yaw_rate     (e3^T w_ref = -eta2 u2: u2 > 0 turns left)
    Right / d    yaw right    u2 = -yaw_rate
    Up    / w    pitch up     u3 = -pitch_rate   (e2^T w_ref = -eta3 u3: u3 < 0 lifts the nose)
    Down  / s    pitch down   u3 = +pitch_rate
    + (or =)     accelerate   u1 = +accel        (e1^T v_ref_dot = eta1 u1)
    - (or _)     decelerate   u1 = -accel
    space        level: every axis centred at once (targets 0)
    q, Ctrl-C    quit

A terminal reports key presses, never releases, and repeats a held key (after a delay of about
0.25-0.6 s, then about 30 times a second). So each axis is a digital stick that springs back: a
press deflects its axis fully in its direction (the opposite direction replaces it at once) and
the axis returns to the centre ``hold_s`` seconds after the last press on it. Holding a key keeps
the axis deflected; a tap deflects it for ``hold_s``. leader/stick.py smooths the steps.

The pure part is :func:`parse_keys` (bytes of a terminal -> key names), :func:`press` (a key ->
the next :class:`KeyState`) and :func:`key_targets` (state, time -> targets (3,)). The shell,
:class:`TerminalKeys`, opens the terminal (``/dev/tty`` by default), puts it in cbreak mode (no
line buffering, no echo; signals and output processing kept, so Ctrl-C still stops the role and
log lines still start at the left margin) and reads what is there without blocking (select with
a zero timeout); it restores the terminal on exit.
"""

from __future__ import annotations

import math
import os
import select
import termios
import time
import tty
from dataclasses import dataclass, replace

import numpy as np

# Key names
UP, DOWN, LEFT, RIGHT = "up", "down", "left", "right"
FASTER, SLOWER, LEVEL, QUIT = "faster", "slower", "level", "quit"
KEYS = (UP, DOWN, LEFT, RIGHT, FASTER, SLOWER, LEVEL, QUIT)

# Escape sequences of the arrow keys: normal (CSI) and application (SS3) cursor mode
_ARROWS = dict(zip("ABCD", (UP, DOWN, RIGHT, LEFT), strict=True))  # the sequences' last byte
_ESCAPES = {f"\x1b{mode}{c}": key for mode in "[O" for c, key in _ARROWS.items()}
_CHARS = {
    "w": UP,
    "s": DOWN,
    "a": LEFT,
    "d": RIGHT,
    "+": FASTER,
    "=": FASTER,  # the unshifted '+' key
    "-": SLOWER,
    "_": SLOWER,
    " ": LEVEL,
    "q": QUIT,
    "\x03": QUIT,  # Ctrl-C, should the terminal deliver it as a byte
}
# axis index in u_user and the direction of each stick key
_AXIS = {FASTER: (0, 1), SLOWER: (0, -1), LEFT: (1, 1), RIGHT: (1, -1), DOWN: (2, 1), UP: (2, -1)}


@dataclass(frozen=True, slots=True, kw_only=True)
class KeyMap:
    """Full deflection of each axis and the spring-back time."""

    accel: float = 1.0  # |u1| of +/- (forward acceleration per eta1) [m/s^2]
    yaw_rate: float = 0.3  # |u2| of left/right (yaw rate per eta2) [rad/s]
    pitch_rate: float = 0.15  # |u3| of up/down (pitch rate per eta3) [rad/s]
    hold_s: float = 0.6  # an axis centres this long after its last key press [s]

    def __post_init__(self) -> None:
        for name in ("accel", "yaw_rate", "pitch_rate", "hold_s"):
            x = getattr(self, name)
            if not (math.isfinite(x) and x > 0.0):
                raise ValueError(f"key map: {name} must be > 0 (got {x})")

    @property
    def full(self) -> np.ndarray:
        """(accel, yaw_rate, pitch_rate): the target of a full deflection of each axis."""
        return np.array([self.accel, self.yaw_rate, self.pitch_rate])


@dataclass(frozen=True, slots=True, kw_only=True)
class KeyState:
    """Deflection (-1, 0, +1) of each axis of u_user and the time of its last press."""

    deflection: tuple[int, int, int] = (0, 0, 0)
    pressed_at: tuple[float, float, float] = (-math.inf, -math.inf, -math.inf)  # [s]
    quit: bool = False


def parse_keys(text: str) -> tuple[list[str], str]:
    """The key names in terminal input ``text``, and the unfinished escape sequence at its end
    (to be prepended to the next read). Unknown keys and sequences are skipped."""
    keys: list[str] = []
    i, n = 0, len(text)
    while i < n:
        c = text[i]
        if c == "\x1b":
            seq = text[i : i + 3]
            if len(seq) < 3 and any(e.startswith(seq) for e in _ESCAPES):
                return keys, text[i:]  # the rest of the sequence is still to come
            if seq in _ESCAPES:
                keys.append(_ESCAPES[seq])
                i += 3
                continue
            # another escape sequence (function key, ...): skip ESC [ params final-byte
            j = i + 1
            if j < n and text[j] in "[O":
                j += 1
                while j < n and not ("@" <= text[j] <= "~"):
                    j += 1
                j += 1
            i = j
            continue
        key = _CHARS.get(c.lower())
        if key is not None:
            keys.append(key)
        i += 1
    return keys, ""


def press(state: KeyState, key: str, now: float) -> KeyState:
    """The key state after ``key`` is pressed at time ``now`` [s]."""
    if key == QUIT:
        return replace(state, quit=True)
    if key == LEVEL:
        return replace(state, deflection=(0, 0, 0), pressed_at=(-math.inf,) * 3)
    if key not in _AXIS:
        raise ValueError(f"press: unknown key {key!r} (known: {', '.join(KEYS)})")
    axis, sign = _AXIS[key]
    deflection = list(state.deflection)
    pressed_at = list(state.pressed_at)
    deflection[axis] = sign
    pressed_at[axis] = now
    return replace(state, deflection=tuple(deflection), pressed_at=tuple(pressed_at))


def key_targets(state: KeyState, now: float, keymap: KeyMap = KeyMap()) -> np.ndarray:
    """The stick targets (u1, u2, u3) at time ``now``: full deflection on every axis pressed
    less than hold_s ago, zero (centred) otherwise."""
    held = np.array([now - t < keymap.hold_s for t in state.pressed_at])
    return np.where(held, np.asarray(state.deflection, dtype=float) * keymap.full, 0.0)


class TerminalError(OSError):
    """No usable terminal for the keyboard station."""


class TerminalKeys:
    """The terminal of the keyboard station: cbreak mode while open, non-blocking reads, and a
    status line rewritten in place. Use as a context manager."""

    def __init__(self, path: str = "/dev/tty") -> None:
        self.path = path
        self.fd: int | None = None
        self._saved: list | None = None

    def __enter__(self) -> TerminalKeys:
        try:
            fd = os.open(self.path, os.O_RDWR | os.O_NOCTTY)
        except OSError as exc:
            raise TerminalError(
                f"keyboard station: cannot open the terminal {self.path!r} ({exc.strerror}); run "
                "it in a terminal (or tmux), or pass --tty /dev/pts/N"
            ) from None
        if not os.isatty(fd):
            os.close(fd)
            raise TerminalError(f"keyboard station: {self.path!r} is not a terminal")
        self.fd = fd
        self._saved = termios.tcgetattr(fd)
        tty.setcbreak(fd, termios.TCSANOW)
        self.write("\x1b[?25l")  # hide the cursor
        return self

    def read(self) -> str:
        """Whatever the terminal has for us now ("" if nothing); never blocks."""
        if self.fd is None:
            return ""
        chunks = []
        while select.select([self.fd], [], [], 0.0)[0]:
            data = os.read(self.fd, 1024)
            if not data:
                break
            chunks.append(data)
        return b"".join(chunks).decode("utf-8", errors="replace")

    def width(self) -> int:
        try:
            return os.get_terminal_size(self.fd).columns if self.fd is not None else 80
        except OSError:
            return 80

    def write(self, text: str) -> None:
        if self.fd is not None:
            try:
                os.write(self.fd, text.encode("utf-8", errors="replace"))
            except OSError:
                pass

    def status(self, line: str) -> None:
        """Rewrite the status line in place (cut to the terminal's width)."""
        self.write("\r" + line[: max(self.width() - 1, 10)] + "\x1b[K")

    def __exit__(self, *exc: object) -> None:
        if self.fd is None:
            return
        self.write("\x1b[?25h\r\n")  # show the cursor, leave the status line
        try:
            if self._saved is not None:
                termios.tcsetattr(self.fd, termios.TCSADRAIN, self._saved)
        finally:
            os.close(self.fd)
            self.fd = None


class KeyboardInput:
    """The keyboard as the station's input: keys read from a terminal, a spring-back stick."""

    name = "keyboard"

    def __init__(self, term: TerminalKeys, keymap: KeyMap = KeyMap(), clock=time.monotonic) -> None:
        self.term = term
        self.keymap = keymap
        self.clock = clock
        self.state = KeyState()
        self._rest = ""

    def poll(self, tick: int, t: float) -> tuple[np.ndarray, bool]:
        """(stick targets (3,), quit requested) now."""
        now = self.clock()
        keys, self._rest = parse_keys(self._rest + self.term.read())
        for key in keys:
            self.state = press(self.state, key, now)
        return key_targets(self.state, now, self.keymap), self.state.quit

    def show(self, line: str) -> None:
        self.term.status(line)


HELP = (
    "keys: arrows/WASD yaw and pitch, +/- speed, space level, q quit "
    "(a key held keeps its axis deflected; released, it centres)"
)
