"""What the dashboard shows of a tick, computed from the messages' states (docs/SYMBOLS.md).

Every function takes arrays with any leading batch axes (ticks, then UAVs) and is the same
mathematics as tools.simulation._record_tick and the recorder, so the monitor's recording and the
run's own time series agree to float rounding:

    h_j,j+1 = p_Nj - p_Nj+1 - R_Nj+1 l_j          formation error of link j -> j+1 (5), {O} [m]
    e_j     = p_Bj - p_Nj                          tracking error, {O} [m]
    v_B     = R_B^T p_B_dot                        inertial velocity in {B} [m/s]
    v       = R_B^T (p_B_dot - v_w), v_side = v(2) air-relative velocity in {B}, its sideways
                                                   component (defines sideslip) [m/s]
    alpha   = asin(v3 / |v|), beta = asin(v2 / |v|), airspeed = |v|   (model/airframe.py)
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from platoon.model.airframe import angle_of_attack, sideslip


def formation_error(vnf_p: np.ndarray, vnf_R: np.ndarray, offsets: np.ndarray) -> np.ndarray:
    """h_j,j+1 (5) of every link: vnf_p (..., N, 3), vnf_R (..., N, 3, 3), offsets l_j (N-1, 3)
    -> (..., N-1, 3) in {O} [m]."""
    R_follower = vnf_R[..., 1:, :, :]
    return vnf_p[..., :-1, :] - vnf_p[..., 1:, :] - (R_follower @ offsets[..., None])[..., 0]  # (5)


def tracking_error(uav_p: np.ndarray, vnf_p: np.ndarray) -> np.ndarray:
    """e_j = p_B - p_N, (..., N, 3) in {O} [m]."""
    return uav_p - vnf_p


def in_body(uav_R: np.ndarray, v_O: np.ndarray) -> np.ndarray:
    """R_B^T v for batches: uav_R (..., 3, 3), v_O (..., 3) in {O} -> (..., 3) in {B}."""
    return (v_O[..., None, :] @ uav_R)[..., 0, :]


@dataclass(frozen=True, slots=True, kw_only=True)
class TickFigures:
    """The figures of T ticks of N UAVs (NaN where a message was missing).

    h_norm (T, N-1) |h_j,j+1| [m]; e_norm (T, N) |e_j| [m]; v_side (T, N) v(2) [m/s];
    alpha, beta (T, N) [rad]; airspeed (T, N) [m/s]; and the worst case over the platoon of each
    of the first three: h_worst, e_worst (T,) max norms, v_side_worst (T,) max |v(2)|.
    """

    h_norm: np.ndarray
    e_norm: np.ndarray
    v_side: np.ndarray
    alpha: np.ndarray
    beta: np.ndarray
    airspeed: np.ndarray
    h_worst: np.ndarray
    e_worst: np.ndarray
    v_side_worst: np.ndarray


def _nanmax(a: np.ndarray) -> np.ndarray:
    """Max over the last axis ignoring NaN (NaN where every entry is NaN or there is none)."""
    if a.shape[-1] == 0:
        return np.zeros(a.shape[:-1])
    filled = np.where(np.isnan(a), -np.inf, a)
    out = filled.max(axis=-1)
    return np.where(np.isneginf(out), np.nan, out)


def tick_figures(
    *,
    vnf_p: np.ndarray,
    vnf_R: np.ndarray,
    uav_p: np.ndarray,
    uav_R: np.ndarray,
    uav_p_dot: np.ndarray,
    v_w: np.ndarray,
    offsets: np.ndarray,
) -> TickFigures:
    """The figures of T ticks: states (T, N, 3) and (T, N, 3, 3), wind v_w (T, N, 3) in {O}."""
    h = formation_error(vnf_p, vnf_R, offsets)
    e = tracking_error(uav_p, vnf_p)
    v_air = in_body(uav_R, uav_p_dot - v_w)
    h_norm = np.sqrt(np.einsum("...i,...i->...", h, h))
    e_norm = np.sqrt(np.einsum("...i,...i->...", e, e))
    with np.errstate(invalid="ignore", divide="ignore"):
        alpha = angle_of_attack(v_air)
        beta = sideslip(v_air)
    airspeed = np.sqrt(np.einsum("...i,...i->...", v_air, v_air))
    v_side = v_air[..., 1]  # air-relative: the sideslip the aerodynamics see
    return TickFigures(
        h_norm=h_norm,
        e_norm=e_norm,
        v_side=v_side,
        alpha=alpha,
        beta=beta,
        airspeed=airspeed,
        h_worst=_nanmax(h_norm),
        e_worst=_nanmax(e_norm),
        v_side_worst=_nanmax(np.abs(v_side)),
    )
