"""PNG plots of a run, in the style of the paper's Fig. 4 (Sec. IV).

Figures are built on ``matplotlib.figure.Figure`` with the Agg canvas directly, never through
``pyplot``: no display, no global backend switch, nothing left open between runs. Each figure
draws all UAVs (or links) of a quantity in one ``plot`` call, coloured along the string
(leader dark, tail light), so 25 UAVs x 8001 rows stay fast.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
from matplotlib import colormaps
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.cm import ScalarMappable
from matplotlib.colors import ListedColormap, Normalize
from matplotlib.figure import Figure
from platoon.tools.recording import Recording, TickStats

DPI = 150
_CMAP = colormaps["viridis"]
_LW = 0.6


def _figure(size=(8.0, 4.5)) -> Figure:
    fig = Figure(figsize=size, layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def _colours(n: int) -> np.ndarray:
    return _CMAP(np.linspace(0.0, 0.9, n)) if n else np.empty((0, 4))


def _colourbar(fig: Figure, ax, n: int, label: str) -> None:
    """A discrete colour bar mapping the line colours to indices 1..n."""
    if n > 1:
        sm = ScalarMappable(norm=Normalize(0.5, n + 0.5), cmap=ListedColormap(_colours(n)))
        fig.colorbar(sm, ax=ax, label=label, pad=0.01)


def _lines(ax, t: np.ndarray, y: np.ndarray) -> None:
    """Columns of y (T', k) against t, one thin line each, coloured along the string."""
    if y.shape[1]:
        ax.set_prop_cycle(color=_colours(y.shape[1]))
        ax.plot(t, y, lw=_LW)


def _positive(y: np.ndarray) -> np.ndarray:
    """y with non-positive and non-finite values masked (NaN), for a log axis."""
    y = np.asarray(y, dtype=float)
    return np.where(np.isfinite(y) & (y > 0), y, np.nan)


def _log_norm_plot(ax, t, norms, t_full, worst, *, label: str, what: str) -> None:
    _lines(ax, t, _positive(norms))
    ax.plot(t_full, _positive(worst), color="k", lw=1.0, label=f"worst {what}")
    ax.set_yscale("log")
    if np.isfinite(_positive(worst)).any() or np.isfinite(_positive(norms)).any():
        ax.legend(loc="upper right")
    ax.set_xlabel("t [s]")
    ax.set_ylabel(label)
    ax.grid(True, which="major", alpha=0.3)


def plot_h(rec: Recording, stats: TickStats, path: Path) -> Path:
    """|h_j,j+1| [m] per link against t (log), worst link per tick (full rate) in black."""
    fig = _figure()
    ax = fig.add_subplot()
    h_norm = np.linalg.norm(rec.h, axis=-1)  # (T', N-1)
    _log_norm_plot(ax, rec.t, h_norm, stats.t, stats.h_max, label="|h_j,j+1| [m]", what="link")
    ax.set_title(f"Formation error per link ({rec.n_uavs - 1} links)")
    if rec.n_uavs == 1:
        ax.text(0.5, 0.5, "single UAV: no links", transform=ax.transAxes, ha="center")
    _colourbar(fig, ax, rec.n_uavs - 1, "link j -> j+1")
    fig.savefig(path, dpi=DPI)
    return path


def plot_e(rec: Recording, stats: TickStats, path: Path) -> Path:
    """|e_j| = |p_B - p_N| [m] per UAV against t (log), worst UAV per tick in black."""
    fig = _figure()
    ax = fig.add_subplot()
    e_norm = np.linalg.norm(rec.e, axis=-1)  # (T', N)
    _log_norm_plot(ax, rec.t, e_norm, stats.t, stats.e_max, label="|e_j| [m]", what="UAV")
    ax.set_title(f"Tracking error UAV - VNF per UAV ({rec.n_uavs} UAVs)")
    _colourbar(fig, ax, rec.n_uavs, "UAV j")
    fig.savefig(path, dpi=DPI)
    return path


def plot_v_side(rec: Recording, path: Path) -> Path:
    """v(2) = e2^T R_B^T (p_B_dot - v_w) [m/s], the sideways air-relative velocity (which
    defines sideslip), per UAV against t."""
    fig = _figure()
    ax = fig.add_subplot()
    _lines(ax, rec.t, rec.v_side)
    ax.axhline(0.0, color="k", lw=0.5)
    ax.set_xlabel("t [s]")
    ax.set_ylabel("v(2) = e2^T R_B^T (p_B_dot - v_w) [m/s]")
    ax.set_title("Sideways air-relative velocity per UAV")
    ax.grid(True, alpha=0.3)
    _colourbar(fig, ax, rec.n_uavs, "UAV j")
    fig.savefig(path, dpi=DPI)
    return path


def plot_trajectory(rec: Recording, path: Path) -> Path:
    """3D paths p_B of all UAVs: east p2, north p1, altitude -p3 [m]; the leader in red."""
    fig = _figure(size=(7.0, 6.0))
    ax = fig.add_subplot(projection="3d")
    east, north, up = rec.uav_p[..., 1], rec.uav_p[..., 0], -rec.uav_p[..., 2]
    colours = _colours(rec.n_uavs)
    for j in range(1, rec.n_uavs):  # one line per UAV: N lines, not N x T' segments
        ax.plot(east[:, j], north[:, j], up[:, j], color=colours[j], lw=0.5)
    ax.plot(east[:, 0], north[:, 0], up[:, 0], color="tab:red", lw=1.5, label="leader (UAV 1)")
    if rec.n_rows:
        ax.scatter(east[0], north[0], up[0], color="k", s=4, label="start")
    finite = np.isfinite(east) & np.isfinite(north) & np.isfinite(up)
    if finite.any():
        lo = np.array([east[finite].min(), north[finite].min(), up[finite].min()])
        hi = np.array([east[finite].max(), north[finite].max(), up[finite].max()])
        mid, half = (lo + hi) / 2, max(float((hi - lo).max()) / 2, 1.0)
        ax.set_xlim(mid[0] - half, mid[0] + half)
        ax.set_ylim(mid[1] - half, mid[1] + half)
        ax.set_zlim(mid[2] - half, mid[2] + half)  # equal scales: the true geometry
    ax.set_xlabel("east p2 [m]")
    ax.set_ylabel("north p1 [m]")
    ax.set_zlabel("altitude -p3 [m]")
    ax.set_title(f"UAV paths ({rec.n_uavs} UAVs)")
    ax.legend(loc="upper left")
    fig.savefig(path, dpi=DPI)
    return path


def plot_states(rec: Recording, path: Path) -> Path:
    """Thrust f_t [N], angle of attack [deg] and |omega_B| [rad/s] per UAV against t."""
    fig = _figure(size=(8.0, 8.0))
    axes = fig.subplots(3, 1, sharex=True)
    series = [
        (rec.uav_f_t, "thrust f_t [N]"),
        (np.degrees(rec.alpha), "angle of attack alpha [deg]"),
        (np.linalg.norm(rec.omega_B, axis=-1), "|omega_B| [rad/s]"),
    ]
    for ax, (y, label) in zip(axes, series, strict=True):
        _lines(ax, rec.t, y)
        ax.set_ylabel(label)
        ax.grid(True, alpha=0.3)
    axes[-1].set_xlabel("t [s]")
    axes[0].set_title("Airframe states and commands per UAV")
    _colourbar(fig, list(axes), rec.n_uavs, "UAV j")
    fig.savefig(path, dpi=DPI)
    return path


def plot_run(rec: Recording, stats: TickStats, out_dir: str | os.PathLike) -> list[Path]:
    """Write h.png, e.png, v_side.png, trajectory.png and states.png into ``out_dir``."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    return [
        plot_h(rec, stats, out / "h.png"),
        plot_e(rec, stats, out / "e.png"),
        plot_v_side(rec, out / "v_side.png"),
        plot_trajectory(rec, out / "trajectory.png"),
        plot_states(rec, out / "states.png"),
    ]
