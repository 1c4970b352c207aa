"""Error-state Kalman filter over the thesis's 16-state model (eq. 19-21, 26-28).

Follows Sola, "Quaternion kinematics for the error-state Kalman filter" (2017), with a
*local* (right) attitude error: ``R_true = R_nominal @ Exp(dtheta)``.

* Nominal state ``x`` (16): ``p_world_m (3)``, ``v_world_mps (3)``, ``q_world_body (4,
  wxyz)``, ``b_g (3) rad/s``, ``b_a (3) m/s^2`` (thesis eq. 19).
* Error state ``dx`` (15): ``dp, dv, dtheta, db_g, db_a``; covariance ``P (15, 15)``.
  Optionally ``k`` more states appended (``P (15 + k, 15 + k)``): first-order
  Gauss-Markov processes ``b' = -b / tau + w`` of stationary 1-sigma ``sigma`` (a
  sensor's slowly varying error, e.g. the camera velocity's, :mod:`bench.backend`),
  propagated exactly: ``F = exp(-dt / tau)``, ``Q = sigma^2 (1 - exp(-2 dt / tau))``.
* Propagation per IMU sample, zero-order hold (eq. 20-21):
  ``p += v dt + 1/2 a dt^2``, ``v += a dt`` with ``a = R (a_m - b_a) + g``,
  ``q = q (x) Exp((w_m - b_g) dt)``; ``P = F P F^T + Q`` with Sola's eq. 270 transition.
* Update (eq. 26-28) in Joseph form ``P = (I-KH) P (I-KH)^T + K R K^T``: the plain
  ``(I-KH) P`` of eq. 28 loses symmetry and positive definiteness in float arithmetic
  over thousands of updates; the Joseph form is algebraically equal for the optimal K.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.stats import chi2

from bench.frames import GRAVITY_WORLD_MPS2

P_, V_, TH_, BG_, BA_ = slice(0, 3), slice(3, 6), slice(6, 9), slice(9, 12), slice(12, 15)


def quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product ``a (x) b`` of two ``(4,)`` wxyz quaternions."""
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return np.array([aw * bw - ax * bx - ay * by - az * bz,
                     aw * bx + ax * bw + ay * bz - az * by,
                     aw * by - ax * bz + ay * bw + az * bx,
                     aw * bz + ax * by - ay * bx + az * bw])


def quat_exp(theta: np.ndarray) -> np.ndarray:
    """``(4,)`` unit quaternion of the rotation vector ``theta (3,)`` (rad)."""
    x, y, z = theta
    angle = math.sqrt(x * x + y * y + z * z)
    if angle < 1e-12:
        return np.array([1.0, 0.5 * x, 0.5 * y, 0.5 * z])
    s = math.sin(0.5 * angle) / angle
    return np.array([math.cos(0.5 * angle), s * x, s * y, s * z])


def quat_to_R(q: np.ndarray) -> np.ndarray:
    """``(3, 3)`` rotation matrix of a unit ``(4,)`` wxyz quaternion."""
    w, x, y, z = q
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


def quat_mul_batch(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise Hamilton products of ``(m, 4)`` wxyz quaternions."""
    aw, ax, ay, az = a.T
    bw, bx, by, bz = b.T
    out = np.empty((len(a), 4))
    out[:, 0] = aw * bw - ax * bx - ay * by - az * bz
    out[:, 1] = aw * bx + ax * bw + ay * bz - az * by
    out[:, 2] = aw * by - ax * bz + ay * bw + az * bx
    out[:, 3] = aw * bz + ax * by - ay * bx + az * bw
    return out


def quat_exp_batch(theta: np.ndarray) -> np.ndarray:
    """``(m, 4)`` unit quaternions of ``(m, 3)`` rotation vectors (rad)."""
    angle = np.linalg.norm(theta, axis=1)
    small = angle < 1e-12
    half = 0.5 * angle
    s = np.where(small, 0.5, np.sin(half) / np.where(small, 1.0, angle))
    return np.concatenate([np.cos(half)[:, None], theta * s[:, None]], axis=1)


def quat_to_R_batch(q: np.ndarray) -> np.ndarray:
    """``(m, 3, 3)`` rotation matrices of ``(m, 4)`` unit wxyz quaternions."""
    w, x, y, z = q.T
    R = np.empty((len(q), 3, 3))
    R[:, 0, 0] = 1 - 2 * (y * y + z * z)
    R[:, 0, 1] = 2 * (x * y - w * z)
    R[:, 0, 2] = 2 * (x * z + w * y)
    R[:, 1, 0] = 2 * (x * y + w * z)
    R[:, 1, 1] = 1 - 2 * (x * x + z * z)
    R[:, 1, 2] = 2 * (y * z - w * x)
    R[:, 2, 0] = 2 * (x * z - w * y)
    R[:, 2, 1] = 2 * (y * z + w * x)
    R[:, 2, 2] = 1 - 2 * (x * x + y * y)
    return R


def skew_batch(w: np.ndarray) -> np.ndarray:
    """``(m, 3, 3)`` cross-product matrices of ``(m, 3)`` vectors."""
    out = np.zeros((len(w), 3, 3))
    out[:, 0, 1], out[:, 0, 2] = -w[:, 2], w[:, 1]
    out[:, 1, 0], out[:, 1, 2] = w[:, 2], -w[:, 0]
    out[:, 2, 0], out[:, 2, 1] = -w[:, 1], w[:, 0]
    return out


def skew(w: np.ndarray) -> np.ndarray:
    """``(3, 3)`` cross-product matrix of ``w (3,)``."""
    x, y, z = w
    return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])


@dataclass(frozen=True)
class ImuNoise:
    """Continuous-time densities (Kalibr convention) that build ``Q``."""

    gyro_noise_density: float  # rad/s/sqrt(Hz)
    accel_noise_density: float  # m/s^2/sqrt(Hz)
    gyro_random_walk: float  # rad/s^2/sqrt(Hz)
    accel_random_walk: float  # m/s^3/sqrt(Hz)


@dataclass
class UpdateOutcome:
    """What one update did: innovation ``y``, its covariance ``S``, NIS, accepted."""

    y: np.ndarray
    S: np.ndarray
    nis: float
    accepted: bool


class ErrorStateEKF:
    """The filter. Call :meth:`propagate` with IMU samples, :meth:`update` with models.

    Attributes:
        p, v: ``(3,)`` world position (m) and velocity (m/s).
        q: ``(4,)`` ``q_world_body`` wxyz.
        b_g, b_a: ``(3,)`` gyro (rad/s) and accel (m/s^2) biases.
        P: ``(n, n)`` error-state covariance, ``n = 15 + k``.
        gm: ``(k,)`` the Gauss-Markov states (``gm_tau_s``, ``gm_sigma``; none by default).
        gate_prob: chi-square gate probability, or None (no gating).
    """

    def __init__(self, *, p: np.ndarray, v: np.ndarray, q: np.ndarray, P0: np.ndarray,
                 noise: ImuNoise, b_g: np.ndarray | None = None, b_a: np.ndarray | None = None,
                 gate_prob: float | None = None,
                 gravity: np.ndarray = GRAVITY_WORLD_MPS2,
                 gm_tau_s: np.ndarray | None = None,
                 gm_sigma: np.ndarray | None = None) -> None:
        self.p = np.array(p, dtype=float)
        self.v = np.array(v, dtype=float)
        self.q = np.array(q, dtype=float) / np.linalg.norm(q)
        self.b_g = np.zeros(3) if b_g is None else np.array(b_g, dtype=float)
        self.b_a = np.zeros(3) if b_a is None else np.array(b_a, dtype=float)
        self.gm_tau = np.zeros(0) if gm_tau_s is None else np.asarray(gm_tau_s, float)
        self.gm_sigma = np.zeros(0) if gm_sigma is None else np.asarray(gm_sigma, float)
        if self.gm_tau.shape != self.gm_sigma.shape or np.any(self.gm_tau <= 0):
            raise ValueError("gm_tau_s and gm_sigma: same length, tau > 0")
        self.gm = np.zeros(len(self.gm_tau))
        self.n = 15 + len(self.gm)
        self.P = np.array(P0, dtype=float)
        if self.P.shape == (15, 15) and self.n > 15:  # the Gauss-Markov states start stationary
            self.P = np.pad(self.P, (0, self.n - 15))
            self.P[15:, 15:] = np.diag(self.gm_sigma ** 2)
        if self.P.shape != (self.n, self.n):
            raise ValueError(f"P0 must be ({self.n}, {self.n}), not {self.P.shape}")
        self.noise = noise
        self.gate_prob = gate_prob
        self.g = np.asarray(gravity, dtype=float)
        # per-second diagonal of Q (Sola eq. 271: variances times dt)
        n = noise
        self._q_rate = np.concatenate([np.zeros(3), np.full(3, n.accel_noise_density ** 2),
                                       np.full(3, n.gyro_noise_density ** 2),
                                       np.full(3, n.gyro_random_walk ** 2),
                                       np.full(3, n.accel_random_walk ** 2)])
        self._diag = np.diag_indices(self.n)
        self._gates: dict[int, float] = {}
        self.reset_interval()

    def reset_interval(self) -> None:
        """Restart the interval accumulators (bias-corrected gyro since the last reset).

        ``acc_q``: ``(4,)`` integrated body rotation ``R_b0_b1`` as a quaternion;
        ``acc_w_dt``: ``(3,)`` integral of the rate (rad); ``acc_t``: duration (s);
        ``acc_dv``: ``(3,)`` the IMU's velocity change ``u(T) = int a`` in W (m/s) and
        ``acc_u_int``: ``int_0^T u(s) ds`` (m), for the interval-mean velocity.
        """
        self.acc_q = np.array([1.0, 0.0, 0.0, 0.0])
        self.acc_w_dt = np.zeros(3)
        self.acc_t = 0.0
        self.acc_dv = np.zeros(3)
        self.acc_u_int = np.zeros(3)

    def interval_mean_offset(self) -> np.ndarray:
        """``(3,)`` ``v(end) - mean(v)`` over the interval since the reset, W (m/s), from
        the IMU alone: ``u(T) - (1/T) int u``; ``a T / 2`` for a constant acceleration."""
        if self.acc_t <= 0.0:
            return np.zeros(3)
        return self.acc_dv - self.acc_u_int / self.acc_t

    @property
    def R(self) -> np.ndarray:
        """``(3, 3)`` ``R_world_body`` of the nominal attitude."""
        return quat_to_R(self.q)

    def propagate(self, gyro_radps: np.ndarray, accel_mps2: np.ndarray, dt_s: float) -> None:
        """One zero-order-hold step with raw IMU readings ``(3,)`` in B (eq. 20-21)."""
        self.propagate_batch(np.reshape(gyro_radps, (1, 3)), np.reshape(accel_mps2, (1, 3)),
                             np.array([dt_s], dtype=float))

    def propagate_batch(self, gyro_radps: np.ndarray, accel_mps2: np.ndarray,
                        dt_s: np.ndarray) -> None:
        """Consecutive zero-order-hold steps (eq. 20-21), vectorised over the samples.

        Step ``i`` holds ``gyro_radps[i]``, ``accel_mps2[i]`` (``(m, 3)``, raw, in B) for
        ``dt_s[i]`` seconds. Identical to ``m`` calls of :meth:`propagate`: the attitude
        chain is a parallel prefix product of the per-step quaternions, velocity and
        position are cumulative sums, and only ``P = F P F^T + Q`` loops (15x15 matmuls).
        """
        keep = dt_s > 0.0
        if not keep.all():
            gyro_radps, accel_mps2, dt_s = gyro_radps[keep], accel_mps2[keep], dt_s[keep]
        m = len(dt_s)
        if m == 0:
            return
        dt = dt_s[:, None]
        a_b = accel_mps2 - self.b_a
        w_dt = (gyro_radps - self.b_g) * dt
        dq = quat_exp_batch(w_dt)
        cum = dq.copy()  # cum[i] = dq[0] (x) ... (x) dq[i]  (Hillis-Steele scan)
        shift = 1
        while shift < m:
            cum[shift:] = quat_mul_batch(cum[:-shift], cum[shift:])
            shift *= 2
        q_seq = quat_mul_batch(np.broadcast_to(self.q, cum.shape), cum)
        q_seq /= np.linalg.norm(q_seq, axis=1, keepdims=True)
        R_seq = quat_to_R_batch(np.concatenate([self.q[None], q_seq[:-1]]))  # at step starts
        a_w = (R_seq @ a_b[:, :, None])[:, :, 0] + self.g
        dv = a_w * dt
        v_seq = self.v + np.cumsum(dv, axis=0)
        v_start = np.concatenate([self.v[None], v_seq[:-1]])
        self.p = self.p + np.sum(v_start * dt + 0.5 * dv * dt, axis=0)
        self.v = v_seq[-1]
        self.q = q_seq[-1]
        # error-state transitions (Sola eq. 270), one per step
        n = self.n
        F = np.broadcast_to(np.eye(n), (m, n, n)).copy()
        F[:, 0, 3] = F[:, 1, 4] = F[:, 2, 5] = dt_s
        F[:, V_, TH_] = -(R_seq @ skew_batch(a_b)) * dt[:, :, None]
        F[:, V_, BA_] = -R_seq * dt[:, :, None]
        F[:, TH_, TH_] = np.swapaxes(quat_to_R_batch(dq), 1, 2)
        F[:, 6, 9] = F[:, 7, 10] = F[:, 8, 11] = -dt_s
        Qd = self._q_rate[None] * dt  # (m, 15) diagonal of Q per step (Sola eq. 271)
        if n > 15:
            decay = np.exp(-dt / self.gm_tau[None])  # (m, k)
            g = np.arange(15, n)
            F[:, g, g] = decay
            Qd = np.concatenate([Qd, self.gm_sigma[None] ** 2 * (1.0 - decay ** 2)], axis=1)
            self.gm = self.gm * decay.prod(axis=0)
        # P_m = Phi P Phi^T + sum_k S_k Q_k S_k^T with S_k = F[m-1] ... F[k+1], Phi = S_{-1}:
        # suffix products by a prefix scan over the reversed stack (log2(m) batched matmuls)
        C = F[::-1].copy()  # C[j] = F[m-1] @ ... @ F[m-1-j] after the scan
        shift = 1
        while shift < m:
            C[shift:] = C[:-shift] @ C[shift:]
            shift *= 2
        Phi = C[-1]
        S = np.concatenate([C[m - 2::-1], np.eye(n)[None]]) if m > 1 else np.eye(n)[None]
        A = (S * np.sqrt(Qd)[:, None, :]).transpose(1, 0, 2).reshape(n, n * m)
        P = Phi @ self.P @ Phi.T + A @ A.T  # sum_k (S_k Q_k^1/2)(S_k Q_k^1/2)^T
        self.P = 0.5 * (P + P.T)
        acc = quat_mul(self.acc_q, cum[-1])
        self.acc_q = acc / math.sqrt(acc @ acc)
        self.acc_w_dt = self.acc_w_dt + w_dt.sum(axis=0)
        self.acc_t += float(dt_s.sum())
        u_end = self.acc_dv + np.cumsum(dv, axis=0)
        u_start = np.concatenate([self.acc_dv[None], u_end[:-1]])
        self.acc_u_int = self.acc_u_int + np.sum((u_start + 0.5 * dv) * dt, axis=0)
        self.acc_dv = u_end[-1]

    def _gate(self, dof: int) -> float:
        if dof not in self._gates:
            self._gates[dof] = float(chi2.ppf(self.gate_prob, dof))
        return self._gates[dof]

    def gate_threshold(self, dof: int) -> float:
        """The chi-square gate of a ``dof``-dimensional update (``inf`` without gating)."""
        return float("inf") if self.gate_prob is None else self._gate(dof)

    def _full(self, H: np.ndarray) -> np.ndarray:
        """``H`` over all ``n`` error states: a 15-column ``H`` does not see the
        Gauss-Markov states (zero columns for them)."""
        return H if H.shape[1] == self.n else np.pad(H, ((0, 0), (0, self.n - H.shape[1])))

    def nis(self, y: np.ndarray, H: np.ndarray, Rm: np.ndarray) -> float:
        """``y^T S^-1 y`` with ``S = H P H^T + Rm``, the update not applied."""
        H = self._full(H)
        S = H @ self.P @ H.T + Rm
        return float(y @ np.linalg.solve(0.5 * (S + S.T), y))

    def update(self, y: np.ndarray, H: np.ndarray, Rm: np.ndarray, *,
               gate: bool = True) -> UpdateOutcome:
        """Kalman update with innovation ``y = z - h(x) (m,)``, ``H (m, 15)`` or
        ``(m, n)`` (a 15-column ``H`` does not see the Gauss-Markov states), ``Rm (m, m)``.

        Eq. 26 (gain), 27 (correction, applied to the error state and injected into the
        nominal state), 28 in Joseph form; then the attitude-error reset (Sola eq. 287).
        With gating on (``gate_prob`` set and ``gate``), an update whose NIS exceeds the
        chi-square quantile is skipped; ``gate=False`` fuses it regardless (recovery).
        """
        H = self._full(H)
        P = self.P
        PHt = P @ H.T
        S = H @ PHt + Rm
        S = 0.5 * (S + S.T)
        S_inv = np.linalg.inv(S)
        nis = float(y @ S_inv @ y)
        if gate and self.gate_prob is not None and nis > self._gate(len(y)):
            return UpdateOutcome(y, S, nis, False)
        K = PHt @ S_inv
        dx = K @ y
        IKH = np.eye(self.n) - K @ H
        P = IKH @ P @ IKH.T + K @ Rm @ K.T
        self._inject(dx)
        # reset Jacobian G = I - [dtheta / 2]x on the attitude block
        G = np.eye(self.n)
        G[TH_, TH_] -= 0.5 * skew(dx[TH_])
        P = G @ P @ G.T
        self.P = 0.5 * (P + P.T)
        return UpdateOutcome(y, S, nis, True)

    def _inject(self, dx: np.ndarray) -> None:
        self.p = self.p + dx[P_]
        self.v = self.v + dx[V_]
        q = quat_mul(self.q, quat_exp(dx[TH_]))
        self.q = q / np.linalg.norm(q)
        self.b_g = self.b_g + dx[BG_]
        self.b_a = self.b_a + dx[BA_]
        self.gm = self.gm + dx[15:]
