"""The H-infinity Kalman filter of section 5.2 (eq. 103-104) as a Drake LeafSystem, optionally
augmented with the robot's parameters (through the regressor) and with disturbance forces."""

from __future__ import annotations

import functools

import numpy as np
from pydrake.common.containers import namedview
from pydrake.common.value import AbstractValue
from pydrake.systems.framework import BasicVector, LeafSystem, ValueProducer

from scara_drake.errors import ConfigError, ThetaTooLargeError
from scara_drake.fastpath import use_kernels
from scara_drake.riccati import as_weight_matrix
from scara_drake.state import POSITION_INDICES, VELOCITY_INDICES

#: Counters kept in the filter's state (reported in metrics.json as kf_<name>).
KF_COUNTERS = ("updates", "rejected_measurements", "theta_violations", "gated_measurements", "dropouts",
               "gate_resyncs", "resets", "parameter_holds", "parameter_projections", "frozen_measurements")

#: the parameters only motion reveals (p1, p2, p3, p5, b1..b4: their regressor columns carry
#: velocities and accelerations); p4, the quill's gravity (column a3 + g), is seen at rest
MOTION_PARAMETERS = np.array([0, 1, 2, 4, 5, 6, 7, 8])

#: C of eq. (79): the sensor measures theta1..theta4 = x1, x3, x5, x7.
C_POSITIONS = np.eye(8)[POSITION_INDICES]
#: output ``estimate``: [x_hat (8), theta_hat (9), d_hat (4)]
ESTIMATE_PARTS = {"x_hat": 8, "theta_hat": 9, "d_hat": 4}
ESTIMATE_SIZE = sum(ESTIMATE_PARTS.values())

#: the parameters' random-walk spread, relative to their nominal values (p1..p5, b1..b4): the
#: inertias and gravity (a payload) move most, I4 (p5) least, the friction in between
PARAMETER_SPREAD = (0.5, 0.5, 0.5, 0.8, 0.3, 0.5, 0.5, 0.5, 0.5)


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


def garrote(delta, sd, k: float):
    """delta max(0, 1 - (k sd / delta)^2) per entry (the non-negative garrote): 0 while |delta|
    is within k standard deviations, then nearly delta (bias (k sd)^2 / delta)."""
    delta = np.asarray(delta, dtype=float)
    with np.errstate(divide="ignore", invalid="ignore"):
        factor = np.where(np.abs(delta) > k * sd, 1.0 - (k * sd / np.where(delta == 0, 1.0, delta)) ** 2, 0.0)
    return delta * factor


class HinfKalmanFilter(LeafSystem):
    """Estimates the full state x (8) from the measured joint positions y = C x + v, and with
    ``parameters`` the robot's p1..p5, b1..b4 (theta), with ``forces`` generalized
    disturbance forces d (4, in input units).

    State z = [x (8), d (4) if forces, theta (9) if parameters]; d and theta are random walks,
    and the model is x' = f(x; theta) + g(x; theta)(u + d): the dynamics are linear in theta
    (``ScaraModel.regressor``), so dx'/dtheta = [0; -M^-1 Y(q, q', q'')] and dx'/dd = g(x).

    Recursion, once per sampling period Ts (eq. 103-104):

        time update (from the last posterior, with the torque u held over the period)
            z^-(k) = x(k-1) propagated by the nonlinear model (RK4) at theta, d kept  [E22]
            P^-(k) = Phi P(k-1) Phi^T + Qn,   Phi = exp(F Ts), F = dz'/dz at (z(k-1), u)
        measurement update, on the channels that pass the screen
            S = C P^- C^T + R,   K0 = P^- C^T S^-1                 (the Kalman gain)
            P0 = (I - K0 C) P^- (I - K0 C)^T + K0 R K0^T            (Joseph form)
            P(k) = (P0^-1 - theta W)^-1,  K(k) = P(k) P0^-1 K0      (eq. 103's P^- D and K)
            z(k) = z^-(k) + K(k) [y(k) - C z^-(k)]

    With the full Kalman gain this is eq. (103) exactly (P0^-1 = P^-^-1 + C^T R^-1 C); the
    Joseph form stays right for the modified gains below. theta = 0 is the standard (extended)
    Kalman filter. The printed time update uses the true state and drops the linearization's
    affine term (docs/ERRATA.md E22). theta must keep P0^-1 - theta W positive definite; a
    step where it does not uses theta = 0 and is counted (``theta_violations``);
    :meth:`check_theta` refuses such a theta at configuration time. W acts on x only.

    Parameter estimation, robustified (a joint EKF on parameters overshoots in a violent start
    and is biased under strong excitation; measured on setpoint3): theta is a *consider* state
    (no update, ``parameter_holds``) while the innovation's NIS nu^T S^-1 nu exceeds
    ``hold_nis`` (the linearization does not hold there); it moves by ``partial`` of its
    Kalman correction; it is kept within ``p_bounds`` x nominal (p1..p5) and ``b_bounds`` x
    nominal (b1..b4) with M positive definite, else the prior value is kept
    (``parameter_projections``); at rest (every joint slower than ``rest_speed``) only p4,
    the quill's gravity, is updated
    (:meth:`at_rest`: the others would learn the noise). The controller is given theta_c (output ``theta_hat``):
    nominal + the garrote of (theta - nominal) at ``significance`` standard deviations of the
    filter's own covariance, so the nominal model is kept until the data move a parameter
    beyond its noise (nominal tracking needs the model to ~1e-5 relative); while blind (a
    dropout) the prediction uses theta_c as well.

    Bad measurements never enter the estimate: a channel that is NaN or Inf is rejected
    (``rejected_measurements``), a sample with no finite channel is a dropout (predict-only,
    ``dropouts``), a channel bit-identical for ``freeze_after`` samples is a frozen sensor
    (rejected, ``frozen_measurements``; 0 turns the check off: a noise-free sensor repeats
    legitimately), and innovation gating rejects a finite channel whose innovation exceeds
    ``gate`` standard deviations of S (a spike, ``gated_measurements``); the update then uses
    the remaining channels. A channel gated ``resync_after`` samples in a row is accepted
    again (``gate_resyncs``). If the recursion breaks down numerically the filter restarts from
    the measured positions with P0 and the nominal parameters (``resets``).

    Ports: inputs ``y`` (4) and ``u`` (4, the torque the actuators applied over the last
    period); outputs ``x_hat`` (8, x(k) at t_k: direct feedthrough from y and u),
    ``theta_hat`` (9, theta_c; the nominal parameters without ``parameters``) and ``d_hat``
    (4; zeros without ``forces``), and ``estimate`` (21), the three stacked. The sample is
    computed once: on the numpy path in a cache entry, on the kernel path as the value of a
    fifth output, ``posterior`` (:meth:`posterior_parts`: the memory stored by the update,
    whose head is x_hat, then theta_hat and d_hat), which the closed loop splits with a C++
    Demultiplexer: one Python call per sample for the three estimates and the update.

    ``kernels`` (default: when available, :func:`scara_drake.fastpath.use_kernels`): the
    sample is computed by :func:`scara_drake.kernels.kf_step_into` (its ahead-of-time compiled
    copy when built, :mod:`scara_drake.compiled`; equal to :meth:`step` to ~1e-14,
    tests/test_kernels.py); ``False`` selects :meth:`step` (numpy), the reference.
    """

    def __init__(self, model, *, Ts: float = 1e-3, theta: float = 0.01, W=None, Q=None, R=None, x0=None,
                 P0=None, gate: float = 10.0, resync_after: int = 5, parameters: bool = False,
                 forces: bool = False, parameter_prior: float = 0.2, parameter_walk: float = 3e-4,
                 parameter_spread=PARAMETER_SPREAD, hold_nis: float = 30.0, partial: float = 0.7,
                 p_bounds=(0.2, 5.0), b_bounds=(0.2, 3.0), significance: float = 3.0, force_bandwidth: float = 300.0,
                 rest_speed: float = 1e-2,
                 force_prior=(1.0, 1.0, 25.0, 0.01), payload_prior_kg: float = 0.0, freeze_after: int = 0,
                 kernels: bool | None = None,
                 name: str = "hinf_kalman_filter"):
        super().__init__()
        self.set_name(name)
        if not (np.isfinite(Ts) and Ts > 0):
            raise ConfigError(f"Ts = {Ts!r}: the sampling period must be > 0")
        if not (np.isfinite(theta) and theta >= 0):
            raise ConfigError(f"theta = {theta!r}: must be finite and >= 0")
        if not gate > 0:
            raise ConfigError(f"gate = {gate!r}: the innovation gate (in standard deviations) must be > 0")
        if not (np.isfinite(rest_speed) and rest_speed >= 0):
            raise ConfigError(f"rest_speed = {rest_speed!r}: must be finite and >= 0 (0: no rest hold)")
        if not (np.isfinite(payload_prior_kg) and payload_prior_kg >= 0):
            raise ConfigError(f"payload_prior_kg = {payload_prior_kg!r}: the payload's prior standard deviation "
                              "must be finite and >= 0 [kg]")
        if not 0 < partial <= 1:
            raise ConfigError(f"partial = {partial!r}: the parameters' share of their update must be in (0, 1]")
        self.model = model
        self.Ts = float(Ts)
        self.theta = float(theta)
        self.parameters, self.forces = bool(parameters), bool(forces)
        self.n = n = 8 + 4 * self.forces + 9 * self.parameters
        self.d_slice = slice(8, 12) if self.forces else None
        start = 8 + 4 * self.forces
        self.theta_slice = slice(start, start + 9) if self.parameters else None
        self.theta_nominal = np.asarray(model.theta_params, dtype=float).copy()

        # process noise per step: mostly on the velocities (unmodelled accelerations)
        q_x = np.tile([1e-10, 1e-4], 4) * self.Ts if Q is None else Q
        p0_x = (np.tile([1e-10, 1e-8], 4) if self.parameters else np.tile([1e-4, 1e-2], 4)) if P0 is None else P0
        Qx = as_weight_matrix(q_x, 8, "KF Q", allow_semidefinite=True)
        P0x = as_weight_matrix(p0_x, 8, "P0")
        blocks_q, blocks_p = [Qx], [P0x]
        if self.forces:
            # bandwidth w of the random walk: q_d = 1e-7 w^2 / (M^-1)_jj^2 per step at mid-range
            minv = np.diag(model.mass_matrix_inverse(model.params.q_mid))
            blocks_q.append(np.diag(1e-7 * force_bandwidth**2 / minv**2))
            blocks_p.append(np.diag(np.broadcast_to(np.asarray(force_prior, float), (4,))))
        if self.parameters:
            spread = np.abs(self.theta_nominal) * np.asarray(parameter_spread, float)
            blocks_q.append(np.diag((parameter_walk * spread) ** 2))
            prior = np.diag((parameter_prior * self.theta_nominal) ** 2)
            if payload_prior_kg > 0:  # correlated: a payload moves p1..p4 together, along theta'(m)
                v = self.payload_direction(model)
                prior = prior + payload_prior_kg**2 * np.outer(v, v)
            blocks_p.append(prior)
        self.Qn = _block_diag(blocks_q)
        self.P0 = _block_diag(blocks_p)
        self.W = np.zeros((n, n))
        self.W[:8, :8] = as_weight_matrix(np.eye(8) if W is None else W, 8, "W", allow_semidefinite=True)
        self.Rn = as_weight_matrix(1e-8 if R is None else R, 4, "KF R")
        self.C = np.zeros((4, n))
        self.C[:, :8] = C_POSITIONS
        self.gate = float(gate)
        self.resync_after = int(resync_after)
        self.hold_nis = float(hold_nis)
        self.partial = float(partial)
        self.significance = float(significance)
        self.freeze_after = int(freeze_after)
        self.rest_speed = float(rest_speed)
        lo = self.theta_nominal * np.r_[np.full(5, p_bounds[0]), np.full(4, b_bounds[0])]
        hi = self.theta_nominal * np.r_[np.full(5, p_bounds[1]), np.full(4, b_bounds[1])]
        self.theta_bounds = (lo, hi)

        z0 = np.zeros(n)
        z0[:8] = np.zeros(8) if x0 is None else np.asarray(x0, dtype=float).reshape(8)
        if self.parameters:
            z0[self.theta_slice] = self.theta_nominal
        # one state vector: [z, P, counters, gated run (4), blind (1), frozen run (4), last y (4)]
        self._nc = len(KF_COUNTERS)
        self.Counters = namedview("KfCounters", KF_COUNTERS)
        layout = [("z", n), ("P", n * n), ("counters", self._nc), ("gated_run", 4), ("blind", 1),
                  ("frozen_run", 4), ("y_last", 4)]
        self._slices, offset = {}, 0
        for key, size in layout:
            self._slices[key] = slice(offset, offset + size)
            offset += size
        memory = np.zeros(offset)
        memory[self._slices["z"]] = z0
        memory[self._slices["P"]] = self.P0.ravel()
        memory[self._slices["y_last"]] = np.nan
        self._y = self.DeclareVectorInputPort("y", 4)
        self._u = self.DeclareVectorInputPort("u", 4)
        self._memory = self.DeclareDiscreteState(memory)
        tickets = {self.xd_ticket(), self._y.ticket(), self._u.ticket()}
        self.kernels = use_kernels(kernels)
        if self.kernels:  # one kernel call per sample, into the value of the ``posterior`` port
            from scara_drake import kernels as K
            from scara_drake.compiled import hot_path

            self._kcfg, self._kstep, self._msize = K.kf_config(self), hot_path().kf_step_into, offset
            edges = np.cumsum([0, *self.posterior_parts().values()])
            self._parts = {name: slice(a, b) for name, a, b in zip(self.posterior_parts(), edges[:-1], edges[1:])}
            part = {name: functools.partial(self._posterior_part, name) for name in ESTIMATE_PARTS}
            calcs = (None, part["x_hat"], part["theta_hat"], part["d_hat"], self._update_kernel, self._estimate_kernel)
        else:
            calcs = (self._calc_estimate, self._calc_x_hat, self._calc_theta_hat, self._calc_d_hat, self._update,
                     self._calc_estimate_port)
            self._cache = self.DeclareCacheEntry(
                description="estimate", prerequisites_of_calc=tickets,
                value_producer=ValueProducer(allocate=lambda: AbstractValue.Make(_Estimate(n)), calc=calcs[0]))
        self.DeclareVectorOutputPort("x_hat", BasicVector(8), calcs[1], prerequisites_of_calc=tickets)
        self.DeclareVectorOutputPort("theta_hat", BasicVector(9), calcs[2], prerequisites_of_calc=tickets)
        self.DeclareVectorOutputPort("d_hat", BasicVector(4), calcs[3], prerequisites_of_calc=tickets)
        # the three in one vector: a loop that splits it in C++ pays one Python call per sample
        self.DeclareVectorOutputPort("estimate", BasicVector(ESTIMATE_SIZE), calcs[5], prerequisites_of_calc=tickets)
        if self.kernels:
            # the port is the sample's cache (Drake caches output ports): no cache entry between
            # the kernel and the C++ Demultiplexer that splits it, one Python call per sample
            self._posterior = self.DeclareVectorOutputPort(
                "posterior", BasicVector(K.kf_out_size(n)), self._calc_posterior_kernel, prerequisites_of_calc=tickets)
        self.DeclarePeriodicDiscreteUpdateEvent(period_sec=self.Ts, offset_sec=0.0, update=calcs[4])

    @staticmethod
    def payload_direction(model) -> np.ndarray:
        """d theta / d m_payload [per kg]: the change of (p1..p5, b1..b4) that 1 kg on the tool
        makes (linear in the mass for a point payload; p5, the friction: 0)."""
        return type(model)(model.params.with_payload(1.0)).theta_params - np.asarray(model.theta_params, float)

    # ---------------------------------------------------------------- the model at z
    def split(self, z):
        """(x, d, theta) of an augmented state (d = 0, theta = nominal when not estimated)."""
        d = z[self.d_slice] if self.forces else np.zeros(4)
        theta = z[self.theta_slice] if self.parameters else self.theta_nominal
        return z[:8], d, theta

    def _model_at(self, theta):
        return self.model if np.array_equal(theta, self.theta_nominal) else self.model.with_theta(theta)

    # ---------------------------------------------------------------- the recursion
    def time_update(self, z, P, u, theta=None):
        """eq. (104), with the nonlinear propagation of the estimate (E22): RK4 over Ts at the
        parameters ``theta`` (default: the estimate's own), d held. (A one-evaluation Taylor
        step was tried: 1e-3 off RK4 at large torques on the light wrist, so RK4 stays.)"""
        x, d, theta_z = self.split(z)
        model = self._model_at(theta_z if theta is None else theta)
        force = u + d
        A, B = model.jacobians(x, force)
        F = np.zeros((self.n, self.n))
        F[:8, :8] = A
        if self.forces:
            F[:8, self.d_slice] = B
        if self.parameters:
            q, v = x[POSITION_INDICES], x[VELOCITY_INDICES]
            qdd = model.xdot(x, force)[VELOCITY_INDICES]
            F[VELOCITY_INDICES[:, None], np.arange(self.theta_slice.start, self.theta_slice.stop)[None, :]] = \
                -B[VELOCITY_INDICES] @ model.regressor(q, v, qdd)
        Phi = discretize(F, self.Ts)
        z_prior = np.array(z, dtype=float)
        z_prior[:8] = rk4_step(model, x, force, self.Ts)
        return z_prior, Phi @ P @ Phi.T + self.Qn

    def innovation(self, z_prior, P_prior, y):
        """(nu, S): the innovation of every channel (0 where y is not finite) and its covariance."""
        finite = np.isfinite(y)
        nu = np.where(finite, y - z_prior[POSITION_INDICES], 0.0)
        S = P_prior[POSITION_INDICES[:, None], POSITION_INDICES[None, :]] + self.Rn
        return nu, S

    def measurement_update(self, z_prior, P_prior, y, theta=None, channels=None, hold_parameters=False,
                           at_rest=False):
        """eq. (103) on the measured ``channels`` (default all) in the Joseph form; the parameters'
        rows of the gain are scaled by ``partial``, or zeroed with ``hold_parameters``; ``at_rest``
        zeroes the rows of the parameters only motion reveals (all but p4, the quill's gravity).
        Returns (z, P, theta_ok); raises LinAlgError when a matrix is singular."""
        theta = self.theta if theta is None else theta
        use = np.ones(4, bool) if channels is None else np.asarray(channels, bool)
        C = self.C[use]
        Rn = self.Rn[np.ix_(use, use)]
        nu = y[use] - C @ z_prior
        S = C @ P_prior @ C.T + Rn
        K0 = np.linalg.solve(S, C @ P_prior).T                    # K0 = P^- C^T S^-1
        if self.parameters:
            K0[self.theta_slice] *= 0.0 if hold_parameters else self.partial
            if at_rest:
                K0[self.theta_slice.start + MOTION_PARAMETERS] = 0.0
        IKC = np.eye(self.n) - K0 @ C
        P0 = IKC @ P_prior @ IKC.T + K0 @ Rn @ K0.T               # Joseph form
        K, P, ok = K0, P0, True
        if theta > 0:
            info = np.linalg.inv(P0) - theta * self.W             # P(k)^-1 = P0^-1 - theta W
            try:
                np.linalg.cholesky(0.5 * (info + info.T))
                G = np.linalg.inv(np.eye(self.n) - theta * P0 @ self.W)
                K, P = G @ K0, G @ P0
            except np.linalg.LinAlgError:
                ok = False                                          # theta too large here: theta = 0
        if at_rest:  # held: the H-infinity correction G K0 mixes the state's rows into theta's
            K = K.copy()
            K[self.theta_slice.start + MOTION_PARAMETERS] = 0.0
        return z_prior + K @ nu, 0.5 * (P + P.T), ok

    def at_rest(self, z_prior) -> bool:
        """Every joint slower than ``rest_speed`` [rad/s, m/s] in the prior. There only the
        quill's gravity (p4) is seen (a start from rest loses ~2 ms of the accelerations: at
        10 rad/s^2 a joint leaves the band in 1 ms; a threshold on the model's acceleration
        was tried and fired on the filter's own noise: 14 of 50 samples at rest): the
        other parameters would learn the noise, and they did, steadily (errors in the
        regressor's variables shrink the inertias): p3 drifted to 0.46 of its value after 190 s
        at rest and the Riccati equation at rho became infeasible (rho backed off 33,427 times
        in 200 s). 0 turns the rest hold off."""
        return bool(self.rest_speed > 0 and np.all(np.abs(z_prior[1:8:2]) < self.rest_speed))

    def screen(self, z_prior, P_prior, y, gated_run, frozen):
        """Which channels to use: finite, not frozen, and inside the innovation gate unless the
        channel has been gated ``resync_after`` times in a row. Returns (use, rejected, gated,
        resync, nis) with nis the normalized innovation squared over the finite channels."""
        finite = np.isfinite(y) & ~frozen
        nu, S = self.innovation(z_prior, P_prior, np.where(finite, y, np.nan))
        outside = finite & (np.abs(nu) > self.gate * np.sqrt(np.diag(S)))
        resync = outside & (gated_run >= self.resync_after)
        gated = outside & ~resync
        use = finite & ~gated
        nis = float(nu[use] @ np.linalg.solve(S[np.ix_(use, use)], nu[use])) if use.any() else 0.0
        return use, ~finite, gated, resync, nis

    def for_controller(self, z, P):
        """theta_c: the nominal parameters plus the garrote of the estimate's change at
        ``significance`` standard deviations (what the output ``theta_hat`` gives)."""
        _, _, theta = self.split(z)
        if not self.parameters:
            return theta
        delta = theta - self.theta_nominal
        S = P[self.theta_slice, self.theta_slice]
        sd = np.sqrt(np.maximum(np.diag(S), 0.0))
        return self.theta_nominal + garrote(delta, sd, self.significance)

    def _project(self, z_new, z_prior):
        """Keep theta within its bounds and M positive definite (else the prior theta)."""
        if not self.parameters:
            return False
        lo, hi = self.theta_bounds
        theta = np.clip(z_new[self.theta_slice], lo, hi)
        if not self.model.with_theta(theta).plausible():
            theta = z_prior[self.theta_slice]
        projected = bool(np.any(theta != z_new[self.theta_slice]))
        z_new[self.theta_slice] = theta
        return projected

    def check_theta(self, x, u=None, steps: int = 2000):
        """Raise :class:`ThetaTooLargeError` if theta violates the positivity condition of
        section 5.2 while the 8-state covariance converges at a fixed linearization (x, u)."""
        if self.theta == 0:
            return
        u = np.zeros(4) if u is None else u
        A, _ = self.model.jacobians(np.asarray(x, float), np.asarray(u, float))
        Phi = discretize(A, self.Ts)
        CtRinvC = C_POSITIONS.T @ np.linalg.inv(self.Rn) @ C_POSITIONS
        P, Qn, W = self.P0[:8, :8].copy(), self.Qn[:8, :8], self.W[:8, :8]
        for _ in range(steps):
            P_prior = Phi @ P @ Phi.T + Qn
            M = np.linalg.inv(P_prior) - self.theta * W + CtRinvC
            eig = np.linalg.eigvalsh(0.5 * (M + M.T)).min()
            if eig <= 0:
                bound = np.linalg.eigvalsh(np.linalg.inv(P_prior) + CtRinvC).min() / max(
                    np.linalg.eigvalsh(W).max(), 1e-300)
                raise ThetaTooLargeError(
                    f"KF theta = {self.theta:g} is too large: P^-(k)^-1 - theta W + C^T R^-1 C has "
                    f"eigenvalue {eig:.3g} <= 0; theta must be below ~{bound:.3g} here")
            P = np.linalg.inv(M)
            P = 0.5 * (P + P.T)

    # ---------------------------------------------------------------- one sample
    def step(self, memory, y, u):
        """The estimate at t_k from the stored memory, y(t_k) and the torque of the last period:
        (z, P, counter increments, gated_run, blind, frozen_run)."""
        view = self._view(memory)
        z_last, P_last = view["z"], view["P"].reshape(self.n, self.n)
        first = view["counters"][0] == 0  # the first sample has no previous period to propagate over
        blind = view["blind"][0]
        frozen_run = np.where(np.isfinite(y) & (y == view["y_last"]), view["frozen_run"] + 1, 0.0)
        frozen = (frozen_run >= self.freeze_after) if self.freeze_after > 0 else np.zeros(4, bool)
        z, P = z_last.copy(), P_last.copy()
        with np.errstate(all="ignore"):  # a diverged estimate is caught below, not warned about
            if not first:
                theta = self.for_controller(z_last, P_last) if (blind > 0 and self.parameters) else None
                z, P = self.time_update(z_last, P_last, u, theta)
            use, rejected, gated, resync, nis = self.screen(z, P, y, view["gated_run"], frozen)
            theta_ok, reset, projected, held = True, False, False, False
            if use.any():
                held = self.parameters and nis > self.hold_nis
                rest = self.parameters and self.at_rest(z)
                try:
                    z_new, P, theta_ok = self.measurement_update(z, P, y, channels=use, hold_parameters=held,
                                                                 at_rest=rest)
                    projected = self._project(z_new, z)
                    z = z_new
                except np.linalg.LinAlgError:
                    reset = True
        if reset or not (np.all(np.isfinite(z)) and np.all(np.isfinite(P))):
            reset = True
            z = z_last.copy() if np.all(np.isfinite(z_last)) else np.zeros(self.n)
            z[POSITION_INDICES] = np.where(np.isfinite(y), y, z[POSITION_INDICES])
            if self.forces:
                z[self.d_slice] = 0.0
            if self.parameters:
                z[self.theta_slice] = self.theta_nominal
            P = self.P0.copy()
        increments = np.array([1, rejected.any(), not theta_ok, gated.any(), rejected.all() and not frozen.any(),
                               resync.any(), reset, held, projected, frozen.any()], dtype=float)
        return (z, P, increments, np.where(gated, view["gated_run"] + 1, 0.0),
                blind + 1 if not use.any() else 0.0, frozen_run)

    # ---------------------------------------------------------------- Drake plumbing
    def _view(self, memory) -> dict:
        return {key: memory[s] for key, s in self._slices.items()}

    def _calc_estimate(self, context, value):
        estimate = value.get_mutable_value()
        memory = context.get_discrete_state(self._memory).get_value()
        y = self._y.Eval(context)
        estimate.set(*self.step(memory, y, self._u.Eval(context)), y)
        estimate.theta_c = self.for_controller(estimate.z, estimate.P)

    def _estimate(self, context) -> "_Estimate":
        return self._cache.Eval(context)

    def _calc_x_hat(self, context, output):
        output.SetFromVector(self._estimate(context).z[:8])

    def _calc_theta_hat(self, context, output):
        output.SetFromVector(self._estimate(context).theta_c)

    def _calc_d_hat(self, context, output):
        output.SetFromVector(self.split(self._estimate(context).z)[1])

    def _calc_estimate_port(self, context, output):
        e = self._estimate(context)
        out = output.get_mutable_value()
        out[:8], out[8:17], out[17:21] = e.z[:8], e.theta_c, self.split(e.z)[1]

    def _update(self, context, discrete_state):
        e = self._estimate(context)
        memory = context.get_discrete_state(self._memory).get_value().copy()
        view = self._view(memory)
        view["z"][:] = e.z
        view["P"][:] = e.P.ravel()
        view["counters"][:] += e.increments
        view["gated_run"][:] = e.gated_run
        view["blind"][:] = e.blind
        view["frozen_run"][:] = e.frozen_run
        view["y_last"][:] = e.y
        discrete_state.get_mutable_vector(self._memory).SetFromVector(memory)

    # ---------------------------------------------------------------- the kernel path
    def _calc_posterior_kernel(self, context, output):
        self._kstep(self._kcfg, context.get_discrete_state_vector().value(), self._y.Eval(context),
                    self._u.Eval(context), output.get_mutable_value())

    def posterior_parts(self) -> dict:
        """The ``posterior`` port's layout (kernel path): name -> size, in order; ``x_hat`` is
        the head of the stored memory, ``memory_rest`` the remainder of it."""
        return {"x_hat": 8, "memory_rest": self._msize - 8, "theta_hat": 9, "d_hat": 4}

    def _posterior_part(self, name, context, output):
        output.SetFromVector(self._posterior.Eval(context)[self._parts[name]])

    def _estimate_kernel(self, context, output):
        out = self._posterior.Eval(context)
        output.get_mutable_value()[:] = np.concatenate([out[self._parts[name]] for name in ESTIMATE_PARTS])

    def _update_kernel(self, context, discrete_state):
        discrete_state.set_value(0, self._posterior.Eval(context)[:self._msize])

    # ---------------------------------------------------------------- inspection
    def posterior(self, context):
        """(z, P) stored in this system's (sub)context: the estimate of the last update."""
        view = self._view(context.get_discrete_state(self._memory).get_value())
        return view["z"].copy(), view["P"].reshape(self.n, self.n).copy()

    def gated_run(self, context) -> np.ndarray:
        return self._view(context.get_discrete_state(self._memory).get_value())["gated_run"].copy()

    def set_posterior(self, context, z=None, P=None, gated_run=None, updates=None) -> None:
        """Write (parts of) the stored estimate into this system's (sub)context (tests, hand-backs)."""
        memory = context.get_discrete_state(self._memory).get_value().copy()
        view = self._view(memory)
        if z is not None:
            view["z"][:] = z
        if P is not None:
            view["P"][:] = np.asarray(P, float).ravel()
        if gated_run is not None:
            view["gated_run"][:] = gated_run
        if updates is not None:
            view["counters"][0] = updates
        context.get_mutable_discrete_state(self._memory).SetFromVector(memory)

    def counters(self, context) -> dict:
        values = self._view(context.get_discrete_state(self._memory).get_value())["counters"]
        return {name: int(v) for name, v in zip(KF_COUNTERS, values)}


class _Estimate:
    """The cache entry: one sample's results."""

    def __init__(self, n: int):
        self.z, self.P = np.zeros(n), np.zeros((n, n))
        self.increments, self.gated_run = np.zeros(len(KF_COUNTERS)), np.zeros(4)
        self.blind, self.frozen_run, self.y = 0.0, np.zeros(4), np.zeros(4)
        self.theta_c = np.zeros(9)

    def set(self, z, P, increments, gated_run, blind, frozen_run, y):
        self.z, self.P, self.increments, self.gated_run = z, P, increments, gated_run
        self.blind, self.frozen_run, self.y = blind, frozen_run, np.array(y, dtype=float)


def _block_diag(blocks) -> np.ndarray:
    n = sum(b.shape[0] for b in blocks)
    out = np.zeros((n, n))
    i = 0
    for b in blocks:
        k = b.shape[0]
        out[i:i + k, i:i + k] = b
        i += k
    return out
