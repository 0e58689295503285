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

import math
from collections.abc import Sequence
from enum import Enum

import numpy as np
from scipy.linalg import expm

from gateway.config import MracGains

__all__ = ["JointMrac", "MracMode", "MracOutput", "torques_to_pressures"]


class MracMode(str, Enum):
    SETTLE = "settle"
    FROZEN = "frozen"


class MracOutput:
    """One tick: torques (pair offsets, kPa), chamber pressures (3 joints x [u+, u-, v+, v-]).

    Values are kept as floats (``pressure_rows`` is what the gateway sends); the array
    views are built when asked for.
    """

    __slots__ = ("tau_values", "pressure_rows", "q_d_values", "mode", "steady")

    def __init__(self, tau: tuple[float, ...], pressure_rows: tuple[tuple[float, ...], ...],
                 q_d: tuple[float, ...], mode: MracMode, steady: bool) -> None:
        self.tau_values = tau
        self.pressure_rows = pressure_rows
        self.q_d_values = q_d
        self.mode = mode
        self.steady = steady

    @property
    def tau(self) -> np.ndarray:
        return np.array(self.tau_values)

    @property
    def pressures_kpa(self) -> np.ndarray:
        return np.array(self.pressure_rows)

    @property
    def q_d(self) -> np.ndarray:
        return np.array(self.q_d_values)


def _pressures(tau: list[float], p_bias_kpa: float, gains: MracGains) -> tuple[tuple[tuple[float, ...], ...], list[bool]]:
    """``torques_to_pressures`` on floats: (rows of [u+, u-, v+, v-], clamped flag per coordinate)."""
    k, lo, hi = gains.kpa_per_torque, gains.p_min_kpa, gains.p_max_kpa
    rows: list[tuple[float, ...]] = []
    clamped: list[bool] = []
    for j in range(0, len(tau), 2):
        tu, tv = tau[j] * k, tau[j + 1] * k
        raw = (p_bias_kpa + tu, p_bias_kpa + -tu, p_bias_kpa + tv, p_bias_kpa + -tv)
        row = tuple([r if lo < r < hi else min(max(r, lo), hi) for r in raw])  # np.clip, NaN kept
        rows.append(row)
        clamped.append(raw[0] != row[0] or raw[1] != row[1])
        clamped.append(raw[2] != row[2] or raw[3] != row[3])
    return tuple(rows), clamped


def torques_to_pressures(tau: np.ndarray, p_bias_kpa: float, gains: MracGains) -> tuple[np.ndarray, np.ndarray]:
    """Antagonistic map around the bias; returns (pressures (joints, 4), clamped flag per coordinate)."""
    t = np.asarray(tau, dtype=float).reshape(-1, 2).reshape(-1).tolist()
    rows, clamped = _pressures(t, float(p_bias_kpa), gains)
    return np.array(rows).reshape(-1, 4), np.array(clamped, dtype=bool)


class _ReferenceModel:
    """q_d'' = ω_n² (r - q_d) - 2 ζ ω_n q_d', discretised exactly (zero-order hold on r)."""

    def __init__(self, tau: float, zeta: float) -> None:
        b = 2.0 / tau
        k = (b / (2.0 * zeta)) ** 2
        self._a = np.array([[-b, -k], [1.0, 0.0]])
        self._bvec = np.array([k, 0.0])
        self._a00, self._a01, self._b0 = -b, -k, float(self._bvec[0])
        self._dt = -1.0
        self._ad = (1.0, 0.0, 0.0, 1.0)
        self._bd = (0.0, 0.0)
        self.qd_dot: list[float] = []
        self.qd: list[float] = []

    def start(self, q: list[float]) -> None:
        self.qd = list(q)
        self.qd_dot = [0.0] * len(q)

    def step(self, r: list[float], dt: float) -> tuple[list[float], list[float], list[float]]:
        if dt != self._dt:  # the loop runs at a fixed rate, so this is computed once
            ad = expm(self._a * dt)
            bd = np.linalg.solve(self._a, (ad - np.eye(2)) @ self._bvec)
            self._ad = tuple(float(v) for v in ad.reshape(-1))
            self._bd = (float(bd[0]), float(bd[1]))
            self._dt = dt
        ad00, ad01, ad10, ad11 = self._ad
        bd0, bd1 = self._bd
        a00, a01, b0 = self._a00, self._a01, self._b0
        qd_dot = [ad00 * v + ad01 * p + bd0 * ri for v, p, ri in zip(self.qd_dot, self.qd, r)]
        qd = [ad10 * v + ad11 * p + bd1 * ri for v, p, ri in zip(self.qd_dot, self.qd, r)]
        self.qd_dot, self.qd = qd_dot, qd
        qd_ddot = [a00 * v + a01 * p + b0 * ri for v, p, ri in zip(qd_dot, qd, r)]
        return qd, qd_dot, qd_ddot


class JointMrac:
    """The arm's six coordinates under one adaptive controller; ``step(q, dt)`` once per tick.

    The state is kept in Python floats: six coordinates are too few for numpy to pay
    for its per-call overhead, and the per-element operations (and the pairwise sum of
    the regressor product) are numpy's, so the results are the same.
    """

    def __init__(self, gains: MracGains, p_bias_kpa: float) -> None:
        self._g = gains
        self._p_bias = float(p_bias_kpa)
        self._q_ref = [float(v) for v in gains.q_ref]
        self._gamma = tuple(float(v) for v in gains.gamma)
        self._ref = _ReferenceModel(gains.tau_ref, gains.zeta_ref)
        self._mode = MracMode.SETTLE
        self._theta = self._theta0()
        self._q_prev: list[float] | None = None
        self._qdot = [0.0] * len(self._q_ref)
        self._steady_s = 0.0

    def _theta0(self) -> list[list[float]]:
        return [[float(v) for v in self._g.theta0] for _ in self._q_ref]

    @property
    def mode(self) -> MracMode:
        return self._mode

    @property
    def theta(self) -> np.ndarray:
        """theta_hat, one row [m, b, k, d] per coordinate."""
        return np.array(self._theta)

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
        self._theta = self._theta0()
        self._q_prev = None
        self._steady_s = 0.0
        self._mode = MracMode.SETTLE

    def set_pressure_bias(self, p_bias_kpa: float) -> None:
        """A new stiffness preset; the joints' dynamics change with it, so settle again afterwards."""
        self._p_bias = float(p_bias_kpa)

    def step(self, q: np.ndarray | Sequence[float], dt: float, qdot: np.ndarray | Sequence[float] | None = None) -> MracOutput:
        """One tick from the measured joint angles (and rates, else differentiated here)."""
        if dt <= 0.0:
            raise ValueError(f"JointMrac.step needs dt > 0, got {dt}")
        n = len(self._q_ref)
        qv = _coordinates(q, n)
        if qv is None:
            raise ValueError(f"JointMrac.step needs {n} joint coordinates, got shape {np.shape(q)}")
        g = self._g
        if self._q_prev is None:
            self._ref.start(qv)
            self._q_prev = qv
            self._qdot = [0.0] * n
        if qdot is None:
            alpha = dt / (dt + 1.0 / (2.0 * math.pi * g.rate_cutoff_hz))
            self._qdot = [d + alpha * ((x - xp) / dt - d) for d, x, xp in zip(self._qdot, qv, self._q_prev)]
            rates = self._qdot
        else:
            rates = np.broadcast_to(np.asarray(qdot, dtype=float), (n,)).tolist()
        self._q_prev = qv

        q_d, qd_dot, qd_ddot = self._ref.step(self._q_ref, dt)
        lam, k_d = g.lam, g.k_d
        tau: list[float] = []
        rows: list[tuple[float, float, float, float]] = []
        slides: list[float] = []
        for i in range(n):
            x, xd = qv[i], rates[i]
            e = x - q_d[i]
            qr_dot = qd_dot[i] - lam * e
            qr_ddot = qd_ddot[i] - lam * (xd - qd_dot[i])
            s = xd - qr_dot
            t0, t1, t2, t3 = self._theta[i]
            tau.append((qr_ddot * t0 + x * t2) + (qr_dot * t1 + 1.0 * t3) - k_d * s)  # numpy's pairwise sum
            rows.append((qr_ddot, qr_dot, x, 1.0))
            slides.append(s)
        pressures, clamped = _pressures(tau, self._p_bias, g)

        if self._mode is MracMode.SETTLE:
            gamma = self._gamma
            for i in range(n):
                if not clamped[i]:
                    th, y, s = self._theta[i], rows[i], slides[i]
                    self._theta[i] = [th[j] - dt * gamma[j] * y[j] * s for j in range(4)]

        still = all([abs(x - r) < g.steady_angle_tol for x, r in zip(qv, self._q_ref)]) and \
            all([abs(v) < g.steady_rate_tol for v in rates])
        self._steady_s = self._steady_s + dt if still else 0.0
        return MracOutput(tuple(tau), pressures, tuple(q_d), self._mode, self.steady)


_F64 = np.dtype(np.float64)


def _coordinates(values: np.ndarray | Sequence[float], n: int) -> list[float] | None:
    """n floats from a vector of shape (n,), else None."""
    a = values if type(values) is np.ndarray and values.dtype is _F64 else np.asarray(values, dtype=float)
    return a.tolist() if a.shape == (n,) else None
