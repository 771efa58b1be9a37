"""A gamepad (joystick) as the operator's stick, through SDL via pygame (optional dependency:
``pip install 'platoon[gamepad]'``).

Axes -> stick targets (pure, :func:`axes_targets`), with a dead zone rescaled so the target is
continuous and exactly 0 inside it (a released stick is exactly centred, which is what the
"level when released" assist of leader/assists.py looks for). Default layout of an Xbox-style
pad under SDL (axis 0/1 left stick x/y, axis 3 or 4 right stick y; y is +1 when pulled back):

    left stick x   yaw     u2 = -x yaw_rate          (left: u2 > 0, turns left)
    left stick y   pitch   u3 = -y pitch_rate        (pushed forward: nose down, u3 > 0)
    right stick y  speed   u1 = -y accel             (pushed forward: accelerate)
    button 0 (A)   level   every target 0 while held
    button 7 (Start) quit

pygame is imported only when a gamepad is opened (:func:`open_gamepad`); without it, or without
a joystick, :class:`GamepadUnavailable` says so plainly. SDL runs with the dummy video driver
(no display needed) and background joystick events allowed (no window to focus).
"""

from __future__ import annotations

import math
import os
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from platoon.leader.keyboard import LEVEL, QUIT, parse_keys


class GamepadUnavailable(RuntimeError):
    """pygame is not installed, or no joystick is connected."""


@dataclass(frozen=True, slots=True, kw_only=True)
class GamepadMap:
    """Which axes and buttons do what, and the full-deflection targets."""

    accel_axis: int = 3
    yaw_axis: int = 0
    pitch_axis: int = 1
    accel: float = 1.5  # |u1| at full deflection [m/s^2 per eta1]
    yaw_rate: float = 0.5  # |u2| [rad/s per eta2]
    pitch_rate: float = 0.25  # |u3| [rad/s per eta3]
    deadzone: float = 0.12  # |axis| below this is centred
    level_button: int = 0
    quit_button: int = 7

    def __post_init__(self) -> None:
        if not 0.0 <= self.deadzone < 1.0:
            raise ValueError(f"gamepad map: deadzone must be in [0, 1) (got {self.deadzone})")


def deadzone(x: float, dz: float) -> float:
    """x in [-1, 1] with |x| <= dz mapped to 0 and the rest rescaled onto (0, 1], continuous."""
    x = max(-1.0, min(1.0, float(x))) if math.isfinite(x) else 0.0
    if abs(x) <= dz:
        return 0.0
    return math.copysign((abs(x) - dz) / (1.0 - dz), x)


def axes_targets(
    axes: Sequence[float], buttons: Sequence[bool], gmap: GamepadMap = GamepadMap()
) -> tuple[np.ndarray, bool]:
    """(stick targets (u1, u2, u3), quit pressed) of a pad's axes and buttons."""

    def axis(i: int) -> float:
        return deadzone(axes[i], gmap.deadzone) if 0 <= i < len(axes) else 0.0

    def button(i: int) -> bool:
        return 0 <= i < len(buttons) and bool(buttons[i])

    target = np.array(
        [
            -axis(gmap.accel_axis) * gmap.accel,
            -axis(gmap.yaw_axis) * gmap.yaw_rate,
            -axis(gmap.pitch_axis) * gmap.pitch_rate,
        ]
    )
    if button(gmap.level_button):
        target = np.zeros(3)
    return target + 0.0, button(gmap.quit_button)  # + 0.0: no -0.0 targets


class Gamepad:
    """An open joystick (pygame). Use :func:`open_gamepad`; close() ends SDL's joystick use."""

    def __init__(self, pygame, joystick) -> None:
        self._pygame = pygame
        self._js = joystick
        self.name = joystick.get_name()

    def read(self) -> tuple[list[float], list[bool]]:
        """The current axes and buttons."""
        self._pygame.event.pump()
        js = self._js
        axes = [float(js.get_axis(i)) for i in range(js.get_numaxes())]
        buttons = [bool(js.get_button(i)) for i in range(js.get_numbuttons())]
        return axes, buttons

    def close(self) -> None:
        self._pygame.joystick.quit()
        self._pygame.display.quit()

    def __enter__(self) -> Gamepad:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def open_gamepad(index: int = 0) -> Gamepad:
    """Joystick ``index`` through pygame; GamepadUnavailable with the reason otherwise."""
    try:
        os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")
        import pygame  # noqa: PLC0415 (optional dependency; imported after the env var is set)
    except ImportError:
        raise GamepadUnavailable(
            "gamepad station: pygame is not installed; install it with "
            "pip install 'platoon[gamepad]' (or pip install pygame), or fly with "
            "--operator keyboard"
        ) from None
    os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
    os.environ.setdefault("SDL_JOYSTICK_ALLOW_BACKGROUND_EVENTS", "1")
    pygame.display.init()  # the event pump needs the video subsystem (dummy: no window)
    pygame.joystick.init()
    count = pygame.joystick.get_count()
    if count <= index:
        pygame.joystick.quit()
        pygame.display.quit()
        raise GamepadUnavailable(
            f"gamepad station: no joystick {index} connected (SDL sees {count}); connect one, "
            "or fly with --operator keyboard"
        )
    js = pygame.joystick.Joystick(index)
    js.init()
    return Gamepad(pygame, js)


class GamepadInput:
    """The gamepad as the station's input; an optional terminal shows the status line and adds
    the keyboard's q (quit) and space (level)."""

    name = "gamepad"

    def __init__(self, pad: Gamepad, gmap: GamepadMap = GamepadMap(), term=None) -> None:
        self.pad = pad
        self.gmap = gmap
        self.term = term

    def poll(self, tick: int, t: float) -> tuple[np.ndarray, bool]:
        axes, buttons = self.pad.read()
        target, quit_ = axes_targets(axes, buttons, self.gmap)
        if self.term is not None:
            keys, _ = parse_keys(self.term.read())
            quit_ = quit_ or QUIT in keys
            if LEVEL in keys:
                target = np.zeros(3)
        return target, quit_

    def show(self, line: str) -> None:
        if self.term is not None:
            self.term.status(line)
