"""Per-joint adaptive controller for the bellows arm (the paper's "MRAC"), and the pressure map.

Law: Slotine-Li (sliding variable + certainty-equivalent feedforward) with a
2nd-order reference model, per generalized coordinate q_i in (u0, v0, u1, v1, u2, v2)
treated as decoupled. Each coordinate is modelled as

    m q'' + b q' + k q + d = tau        (m, b, k, d unknown; d holds gravity/load and rest offset)

which is linear in theta = [m, b, k, d], so with the reference model giving
(q_d, q_d', q_d'') from the commanded 30°:

    e = q - q_d,  q_r' = q_d' - Λ e,  q_r'' = q_d'' - Λ e',  s = q' - q_r' = e' + Λ e
    Y = [q_r'', q_r', q, 1]
    tau = Y theta_hat - K_D s                              (control)
    theta_hat' = -Γ Y^T s                                  (adaptation, Euler per tick)

Then m s' + (b + K_D) s = Y (theta_hat - theta) and V = ½ m s² + ½ θ̃ᵀΓ⁻¹θ̃ gives
V' = -(b + K_D) s² <= 0: s -> 0, so e -> 0.

Why this law: it is the family the BYU lab runs on these joints (reference file §5.1,
Slotine-Li with a 2nd-order reference model), but with the physical regressor
instead of their Gaussian RBF network: four interpretable parameters per coordinate
converge in seconds, the constant term is exactly the "adaptive gain that builds to
account for the added loading" the paper describes, and freezing it (Γ = 0) keeps a
fixed feedforward plus the K_D s damping-and-stiffness term, so normal arm deflection
during displacement control cannot wind anything up.

Modes: SETTLE adapts; FROZEN sets Γ to zero keeping theta_hat (the paper's
"gain set to zero"); reset() returns theta_hat to theta0 and re-starts the
reference model from the measured angles. Adaptation pauses on a coordinate while
one of its chambers sits on a pressure limit (the torque is then not delivered, and
adapting on it would wind the parameters up).

Pressure map per joint: four chambers in two antagonistic pairs,
[u+, u-, v+, v-] = p_bias + c [tau_u, -tau_u, tau_v, -tau_v], clamped to
[p_min, p_max]; "+" is the chamber whose pressure drives that coordinate positive.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import Enum

import numpy as np
from scipy.linalg import expm

from gateway.config import MracGains

__all__ = ["JointMrac", "MracMode", "MracOutput", "torques_to_pressures"]


class MracMode(str, Enum):
    SETTLE = "settle"
    FROZEN = "frozen"


@dataclass(frozen=True)
class MracOutput:
    """One tick: torques (pair offsets, kPa), chamber pressures (3 joints x [u+, u-, v+, v-])."""

    tau: np.ndarray
    pressures_kpa: np.ndarray
    q_d: np.ndarray
    mode: MracMode
    steady: bool


def torques_to_pressures(tau: np.ndarray, p_bias_kpa: float, gains: MracGains) -> tuple[np.ndarray, np.ndarray]:
    """Antagonistic map around the bias; returns (pressures (joints, 4), clamped flag per coordinate)."""
    t = np.asarray(tau, dtype=float).reshape(-1, 2) * gains.kpa_per_torque
    raw = p_bias_kpa + np.stack([t[:, 0], -t[:, 0], t[:, 1], -t[:, 1]], axis=1)
    pressures = np.clip(raw, gains.p_min_kpa, gains.p_max_kpa)
    hit = raw != pressures
    clamped = np.stack([hit[:, 0] | hit[:, 1], hit[:, 2] | hit[:, 3]], axis=1).reshape(-1)
    return pressures, clamped


class _ReferenceModel:
    """q_d'' = ω_n² (r - q_d) - 2 ζ ω_n q_d', discretised exactly (zero-order hold on r)."""

    def __init__(self, tau: float, zeta: float) -> None:
        b = 2.0 / tau
        k = (b / (2.0 * zeta)) ** 2
        self._a = np.array([[-b, -k], [1.0, 0.0]])
        self._bvec = np.array([k, 0.0])
        self._dt = -1.0
        self._ad = np.eye(2)
        self._bd = np.zeros(2)
        self.qd_dot = np.zeros(0)
        self.qd = np.zeros(0)

    def start(self, q: np.ndarray) -> None:
        self.qd = q.copy()
        self.qd_dot = np.zeros_like(q)

    def step(self, r: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        if dt != self._dt:  # the loop runs at a fixed rate, so this is computed once
            self._ad = expm(self._a * dt)
            self._bd = np.linalg.solve(self._a, (self._ad - np.eye(2)) @ self._bvec)
            self._dt = dt
        ad, bd = self._ad, self._bd
        qd_dot = ad[0, 0] * self.qd_dot + ad[0, 1] * self.qd + bd[0] * r
        qd = ad[1, 0] * self.qd_dot + ad[1, 1] * self.qd + bd[1] * r
        self.qd_dot, self.qd = qd_dot, qd
        qd_ddot = self._a[0, 0] * qd_dot + self._a[0, 1] * qd + self._bvec[0] * r
        return qd.copy(), qd_dot.copy(), qd_ddot


class JointMrac:
    """The arm's six coordinates under one adaptive controller; ``step(q, dt)`` once per tick."""

    def __init__(self, gains: MracGains, p_bias_kpa: float) -> None:
        self._g = gains
        self._p_bias = float(p_bias_kpa)
        self._q_ref = np.array(gains.q_ref, dtype=float)
        self._gamma = np.array(gains.gamma, dtype=float)
        self._ref = _ReferenceModel(gains.tau_ref, gains.zeta_ref)
        self._mode = MracMode.SETTLE
        self._theta = np.tile(np.array(gains.theta0, dtype=float), (len(self._q_ref), 1))
        self._q_prev: np.ndarray | None = None
        self._qdot = np.zeros_like(self._q_ref)
        self._steady_s = 0.0

    @property
    def mode(self) -> MracMode:
        return self._mode

    @property
    def theta(self) -> np.ndarray:
        """theta_hat, one row [m, b, k, d] per coordinate."""
        return self._theta.copy()

    @property
    def steady(self) -> bool:
        """Every joint within tolerance of its reference and still for ``steady_hold_s``."""
        return self._steady_s >= self._g.steady_hold_s

    @property
    def p_bias_kpa(self) -> float:
        return self._p_bias

    def settle(self) -> None:
        """Adapt (drive the unloaded arm to the reference; let the gain build under load)."""
        self._mode = MracMode.SETTLE

    def freeze(self) -> None:
        """Adaptation gain to zero; the learned parameters stay."""
        self._mode = MracMode.FROZEN

    def reset(self) -> None:
        """Forget the learned parameters and restart the reference model from the next q."""
        self._theta = np.tile(np.array(self._g.theta0, dtype=float), (len(self._q_ref), 1))
        self._q_prev = None
        self._steady_s = 0.0
        self._mode = MracMode.SETTLE

    def set_pressure_bias(self, p_bias_kpa: float) -> None:
        """A new stiffness preset; the joints' dynamics change with it, so settle again afterwards."""
        self._p_bias = float(p_bias_kpa)

    def step(self, q: np.ndarray, dt: float, qdot: np.ndarray | None = None) -> MracOutput:
        """One tick from the measured joint angles (and rates, else differentiated here)."""
        if dt <= 0.0:
            raise ValueError(f"JointMrac.step needs dt > 0, got {dt}")
        q = np.asarray(q, dtype=float)
        if q.shape != self._q_ref.shape:
            raise ValueError(f"JointMrac.step needs {self._q_ref.size} joint coordinates, got shape {q.shape}")
        g = self._g
        if self._q_prev is None:
            self._ref.start(q)
            self._q_prev = q.copy()
            self._qdot = np.zeros_like(q)
        if qdot is None:
            alpha = dt / (dt + 1.0 / (2.0 * np.pi * g.rate_cutoff_hz))
            self._qdot += alpha * ((q - self._q_prev) / dt - self._qdot)
            qdot = self._qdot
        else:
            qdot = np.asarray(qdot, dtype=float)
        self._q_prev = q.copy()

        q_d, qd_dot, qd_ddot = self._ref.step(self._q_ref, dt)
        e = q - q_d
        qr_dot = qd_dot - g.lam * e
        qr_ddot = qd_ddot - g.lam * (qdot - qd_dot)
        s = qdot - qr_dot
        y = np.stack([qr_ddot, qr_dot, q, np.ones_like(q)], axis=1)
        tau = np.einsum("ij,ij->i", y, self._theta) - g.k_d * s
        pressures, clamped = torques_to_pressures(tau, self._p_bias, g)

        if self._mode is MracMode.SETTLE:
            adapt = ~clamped
            self._theta[adapt] -= dt * self._gamma * y[adapt] * s[adapt, None]

        still = np.all(np.abs(q - self._q_ref) < g.steady_angle_tol) and np.all(np.abs(qdot) < g.steady_rate_tol)
        self._steady_s = self._steady_s + dt if still else 0.0
        return MracOutput(tau, pressures, q_d, self._mode, self.steady)
