"""Control gains of both layers, with the paper's Sec. IV values as defaults."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True, slots=True, kw_only=True)
class VnfGains:
    """Virtual frame layer gains (Sec. II; values of Sec. IV)."""

    b_w: float = 3.0  # roll-rate damping b_omega of (11) [1/s]
    k_w: float = 1.0  # roll-rate drive k_omega of (11) [1/s^2]
    b_theta: float = 1.0  # filtered bank-angle damping b_vartheta of (12) [1/s]
    k_theta: float = 1.0  # filtered bank-angle drive k_vartheta of (12) [1/s]
    k_h: float = 0.5  # formation gain of (14) [1/s]
    gamma1: float = 0.1  # backstepping weight of (15)
    k1: float = 10.0  # twist-error gain of (16) [1/s]
    gamma2: float = 1.0  # backstepping weight of (17)
    k2: float = 1.0  # speed-error gain of (18) [1/s]


@dataclass(frozen=True, slots=True, kw_only=True)
class LocalGains:
    """Local control layer gains (Sec. III; values of Sec. IV)."""

    b_a: float = 4.0  # velocity-error gain of a_des [1/s]
    k_a: float = 4.0  # position-error gain of a_des [1/s^2]
    eps: float = 1.0  # cross term epsilon of P, Q in (21), 0 < eps < b_a
    gamma: float = 16.0  # backstepping weight of (22)
    k: float = 48.0  # nu_a gain of (23) [1/s]
    k_r: float = 1.0  # symmetric-plane error gain of (25) [1/s]
    k_s: float = 1.0  # heading-vector error gain of (26) [1/s] (erratum E3)


@dataclass(frozen=True, slots=True, kw_only=True)
class OperatorScale:
    """Scales eta1..eta3 of the 3-DOF operator input u_user (Sec. IV)."""

    eta1: float = 1.0  # forward acceleration per unit u1 [m/s^2]
    eta2: float = 1.0  # yaw rate per unit u2 [rad/s]
    eta3: float = 1.0  # pitch rate per unit u3 [rad/s]
