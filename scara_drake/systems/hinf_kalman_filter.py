"""The H-infinity Kalman filter of section 5.2 (eq. 103-104) as a Drake LeafSystem."""

from __future__ import annotations

import numpy as np
from pydrake.systems.framework import BasicVector, LeafSystem

from scara_drake.errors import ConfigError, ThetaTooLargeError
from scara_drake.riccati import as_weight_matrix
from scara_drake.state import POSITION_INDICES

#: Counters kept in the filter's discrete state (reported in metrics.json).
KF_COUNTERS = ("updates", "rejected_measurements", "theta_violations", "gated_measurements", "dropouts",
               "gate_resyncs", "resets")

#: C of eq. (79): the sensor measures theta1..theta4 = x1, x3, x5, x7.
C_POSITIONS = np.eye(8)[POSITION_INDICES]



def rk4_step(model, x, u, h: float):
    """One classical Runge-Kutta step of x' = f(x) + g(x) u (eq. 13) with u held."""
    k1 = model.xdot(x, u)
    k2 = model.xdot(x + 0.5 * h * k1, u)
    k3 = model.xdot(x + 0.5 * h * k2, u)
    k4 = model.xdot(x + h * k3, u)
    return x + (h / 6.0) * (k1 + 2 * k2 + 2 * k3 + k4)


def discretize(A, Ts: float):
    """Phi = exp(A Ts), to second order: I + A Ts + (A Ts)^2 / 2."""
    At = A * Ts
    return np.eye(A.shape[0]) + At + 0.5 * At @ At


class HinfKalmanFilter(LeafSystem):
    """Estimates the full state x (8) from the measured joint positions y = C x + v.

    Recursion, once per sampling period Ts (eq. 103-104):

        time update (from the last posterior, with the torque u held over the period)
            x^-(k) = x(k-1) propagated by the nonlinear model (RK4)        [deviates, E22]
            P^-(k) = Phi P(k-1) Phi^T + Q,   Phi = exp(A Ts), A = df/dx at (x(k-1), u)
        measurement update
            D(k)   = [I - theta W P^-(k) + C^T R^-1 C P^-(k)]^-1
            K(k)   = P^-(k) D(k) C^T R^-1
            x(k)   = x^-(k) + K(k) [y(k) - C x^-(k)]
            P(k)   = P^-(k) D(k)

    The printed time update x^-(k+1) = A(k) x(k) + B(k) u(k) uses the true state x(k)
    where the estimate is meant, and a purely linear model drops the affine term of the
    linearization (eq. 19); the filter therefore propagates the estimate with the
    nonlinear model and uses the discretized Jacobian only for the covariance
    (docs/ERRATA.md E22). With theta = 0 this is the standard (extended) Kalman filter.

    The estimate is computed from the stored posterior of the previous period, the torque
    input ``u`` and the current measurement ``y``, so the output port ``x_hat`` is
    x(k) at the sampling instant t_k (direct feedthrough from ``y`` and ``u``; the
    controller's ``u`` is a held state, so there is no algebraic loop).

    Bad measurements never enter the estimate: a channel that is NaN or Inf is rejected
    (``rejected_measurements``), a sample with no finite channel is a dropout (predict-only,
    ``dropouts``), and innovation gating rejects a finite channel whose innovation exceeds
    ``gate`` standard deviations of S = C P^- C^T + R (a spike, ``gated_measurements``). The
    measurement update then uses the remaining channels only. A channel gated ``resync_after``
    samples in a row is accepted again (``gate_resyncs``): a spike lasts a sample or two, a
    run of large innovations means the estimate has drifted, and a filter must not lock
    itself out of its sensor. If the recursion breaks down numerically (a singular or
    non-finite covariance, e.g. after a long unmodelled torque fault), the filter restarts
    from the measured positions with P0 (``resets``) instead of emitting garbage.

    theta must keep P^-(k)^-1 - theta W + C^T R^-1 C positive definite; a step where it
    does not falls back to theta = 0 and is counted (``theta_violations``);
    :meth:`check_theta` refuses such a theta at configuration time.
    """

    def __init__(self, model, *, Ts: float = 1e-3, theta: float = 0.01, W=None, Q=None, R=None,
                 x0=None, P0=None, gate: float = 10.0, resync_after: int = 5):
        super().__init__()
        self.set_name("hinf_kalman_filter")
        if not (np.isfinite(Ts) and Ts > 0):
            raise ConfigError(f"Ts = {Ts!r}: the sampling period must be > 0")
        if not (np.isfinite(theta) and theta >= 0):
            raise ConfigError(f"theta = {theta!r}: must be finite and >= 0")
        self.model = model
        self.Ts = float(Ts)
        self.theta = float(theta)
        self.W = as_weight_matrix(np.eye(8) if W is None else W, 8, "W", allow_semidefinite=True)
        # Process noise: mostly on the velocities (unmodelled accelerations), per step.
        q_default = np.tile([1e-10, 1e-4], 4) * self.Ts
        self.Qn = as_weight_matrix(q_default if Q is None else Q, 8, "KF Q", allow_semidefinite=True)
        self.Rn = as_weight_matrix(1e-8 if R is None else R, 4, "KF R")
        self.Rinv = np.linalg.inv(self.Rn)
        self.C = C_POSITIONS
        self.CtRinvC = self.C.T @ self.Rinv @ self.C
        self.CtRinv = self.C.T @ self.Rinv
        x0 = np.zeros(8) if x0 is None else np.asarray(x0, dtype=float)
        self.P0 = as_weight_matrix(np.tile([1e-4, 1e-2], 4) if P0 is None else P0, 8, "P0")
        if not gate > 0:
            raise ConfigError(f"gate = {gate!r}: the innovation gate (in standard deviations) must be > 0")
        self.gate = float(gate)
        self.resync_after = int(resync_after)
        self._cache_key = None
        self._cache_value = None

        self._y = self.DeclareVectorInputPort("y", 4)
        self._u = self.DeclareVectorInputPort("u", 4)
        self._x = self.DeclareDiscreteState(x0)
        self._P = self.DeclareDiscreteState(self.P0.ravel())
        self._stats = self.DeclareDiscreteState(len(KF_COUNTERS))
        self._gated_run = self.DeclareDiscreteState(4)  # consecutive gated samples per channel
        self.DeclareVectorOutputPort(
            "x_hat", BasicVector(8), self._calc_x_hat,
            prerequisites_of_calc={self.xd_ticket(), self._y.ticket(), self._u.ticket()})
        self.DeclareStateOutputPort("x_hat_latched", self._x)
        self.DeclarePeriodicDiscreteUpdateEvent(period_sec=self.Ts, offset_sec=0.0, update=self._update)

    # ---------------------------------------------------------------- the recursion
    def time_update(self, x, P, u):
        """eq. (104), with the nonlinear propagation of the estimate (E22): RK4 over Ts.
        (A one-evaluation Taylor step with the Jacobian was tried: 1e-3 off RK4 at large
        torques on the light wrist, so RK4 stays.)"""
        A, _ = self.model.jacobians(x, u)
        Phi = discretize(A, self.Ts)
        return rk4_step(self.model, x, u, self.Ts), Phi @ P @ Phi.T + self.Qn

    def measurement_update(self, x_prior, P_prior, y, theta=None, channels=None):
        """eq. (103), with the measured channels ``channels`` (default all). Returns
        (x, P, theta_ok).

        Computed in the equivalent information form: with
        M = P^-^-1 - theta W + C^T R^-1 C, D = [I - theta W P^- + C^T R^-1 C P^-]^-1 = (M P^-)^-1,
        so P^- D = M^-1 and K = P^- D C^T R^-1 = M^-1 C^T R^-1. The Cholesky factorization
        of M is the positivity check of section 5.2; if it fails the step uses theta = 0.
        """
        theta = self.theta if theta is None else theta
        if channels is None or np.all(channels):
            CtRinvC, CtRinv, innovation = self.CtRinvC, self.CtRinv, y - x_prior[POSITION_INDICES]
        else:
            C = self.C[channels]
            Rinv = np.linalg.inv(self.Rn[np.ix_(channels, channels)])
            CtRinv = C.T @ Rinv
            CtRinvC = CtRinv @ C
            innovation = y[channels] - x_prior[POSITION_INDICES][channels]
        info = np.linalg.inv(P_prior) + CtRinvC
        M, ok = info, True
        if theta > 0:
            try:
                np.linalg.cholesky(info - theta * self.W)
                M = info - theta * self.W
            except np.linalg.LinAlgError:
                ok = False
        P = np.linalg.inv(M)
        P = 0.5 * (P + P.T)
        x = x_prior + (P @ CtRinv) @ innovation
        return x, P, ok

    def screen(self, x_prior, P_prior, y, gated_run):
        """Which channels to use: finite, and inside the innovation gate unless the channel
        has been gated ``resync_after`` times in a row. Returns (use, nonfinite, gated, resync)."""
        finite = np.isfinite(y)
        S = P_prior[POSITION_INDICES, POSITION_INDICES] + np.diag(self.Rn)
        with np.errstate(invalid="ignore"):
            outside = finite & (np.abs(y - x_prior[POSITION_INDICES]) > self.gate * np.sqrt(S))
        resync = outside & (gated_run >= self.resync_after)
        gated = outside & ~resync
        return finite & ~gated, ~finite, gated, resync

    def check_theta(self, x, u=None, steps: int = 2000):
        """Raise :class:`ThetaTooLargeError` if theta violates the positivity condition of
        section 5.2 while the covariance converges at a fixed linearization (x, u)."""
        if self.theta == 0:
            return
        u = np.zeros(4) if u is None else u
        A, _ = self.model.jacobians(np.asarray(x, float), np.asarray(u, float))
        Phi = discretize(A, self.Ts)
        P = self.P0.copy()
        for _ in range(steps):
            P_prior = Phi @ P @ Phi.T + self.Qn
            M = np.linalg.inv(P_prior) - self.theta * self.W + self.CtRinvC
            eig = np.linalg.eigvalsh(0.5 * (M + M.T)).min()
            if eig <= 0:
                bound = np.linalg.eigvalsh(np.linalg.inv(P_prior) + self.CtRinvC).min() / max(
                    np.linalg.eigvalsh(self.W).max(), 1e-300)
                raise ThetaTooLargeError(
                    f"KF theta = {self.theta:g} is too large: P^-(k)^-1 - theta W + C^T R^-1 C has "
                    f"eigenvalue {eig:.3g} <= 0; theta must be below ~{bound:.3g} here")
            D = np.linalg.inv(np.eye(8) - self.theta * self.W @ P_prior + self.CtRinvC @ P_prior)
            P = P_prior @ D
            P = 0.5 * (P + P.T)

    def _estimate(self, context):
        state = context.get_discrete_state()
        x = state.get_vector(self._x).get_value()
        P = state.get_vector(self._P).get_value().reshape(8, 8)
        steps = state.get_vector(self._stats).get_value()[0]
        gated_run = state.get_vector(self._gated_run).get_value()
        y = self._y.Eval(context)
        u = self._u.Eval(context)
        key = (context.get_time(), x.tobytes(), P.tobytes(), y.tobytes(), u.tobytes(), steps, gated_run.tobytes())
        if key == self._cache_key:
            return self._cache_value
        if steps > 0:  # the first sample has no previous period to propagate over
            with np.errstate(all="ignore"):  # a diverged estimate is caught below, not warned about
                x, P = self.time_update(x, P, u)
        x_last = state.get_vector(self._x).get_value()
        use, nonfinite, gated, resync = self.screen(x, P, y, gated_run)
        theta_ok, reset = True, False
        if use.any():
            try:
                x, P, theta_ok = self.measurement_update(x, P, y, channels=use)
            except np.linalg.LinAlgError:
                reset = True
        if reset or not (np.all(np.isfinite(x)) and np.all(np.isfinite(P))):
            reset = True
            x = x_last.copy() if np.all(np.isfinite(x_last)) else np.zeros(8)
            x[POSITION_INDICES] = np.where(np.isfinite(y), y, x[POSITION_INDICES])
            P = self.P0.copy()
        events = {"rejected": bool(nonfinite.any()), "dropout": bool(nonfinite.all()), "gated": bool(gated.any()),
                  "resync": bool(resync.any()), "theta_ok": theta_ok, "reset": reset,
                  "gated_run": np.where(gated, gated_run + 1, 0.0)}
        self._cache_key = key
        self._cache_value = (x, P, events)
        return self._cache_value

    def _calc_x_hat(self, context, output):
        output.SetFromVector(self._estimate(context)[0])

    def _update(self, context, discrete_state):
        x, P, ev = self._estimate(context)
        stats = context.get_discrete_state(self._stats).get_value().copy()
        stats += [1, ev["rejected"], not ev["theta_ok"], ev["gated"], ev["dropout"], ev["resync"], ev["reset"]]
        discrete_state.get_mutable_vector(self._x).SetFromVector(x)
        discrete_state.get_mutable_vector(self._P).SetFromVector(P.ravel())
        discrete_state.get_mutable_vector(self._stats).SetFromVector(stats)
        discrete_state.get_mutable_vector(self._gated_run).SetFromVector(ev["gated_run"])

    def counters(self, context) -> dict:
        values = context.get_discrete_state(self._stats).get_value()
        return {name: int(v) for name, v in zip(KF_COUNTERS, values)}
