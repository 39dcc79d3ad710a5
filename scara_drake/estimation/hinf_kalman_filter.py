"""The H-infinity Kalman filter of section 5.2 (eq. 103-104) as a Drake LeafSystem, optionally
augmented with the robot's parameters (through the regressor) and with disturbance forces."""

from __future__ import annotations

import functools

import numpy as np
from pydrake.common.containers import namedview
from pydrake.systems.framework import BasicVector, LeafSystem

from scara_drake.base.errors import ConfigError, ThetaTooLargeError
from scara_drake.base.release import weak_callbacks
from scara_drake.base.state import POSITION_INDICES
from scara_drake.control.riccati import as_weight_matrix
from scara_drake.kernels import hinf_filter
from scara_drake.kernels.compiled import kernels

#: Counters kept in the filter's state (reported in metrics.json as kf_<name>).
KF_COUNTERS = hinf_filter.COUNTERS

#: the parameters only motion reveals (p1, p2, p3, p5, b1..b4: their regressor columns carry
#: velocities and accelerations); p4, the quill's gravity (column a3 + g), is seen at rest
MOTION_PARAMETERS = np.array([0, 1, 2, 4, 5, 6, 7, 8])

#: C of eq. (79): the sensor measures theta1..theta4 = x1, x3, x5, x7.
C_POSITIONS = np.eye(8)[POSITION_INDICES]
#: output ``estimate``: [x_hat (8), theta_hat (9), d_hat (4)]
ESTIMATE_PARTS = {"x_hat": 8, "theta_hat": 9, "d_hat": 4}
ESTIMATE_SIZE = sum(ESTIMATE_PARTS.values())

#: the disturbance forces' models: a random walk of fixed intensity (``force_bandwidth``), or
#: an integrated random walk whose intensity follows the innovations (hinf_filter.step)
FORCE_MODELS = ("random-walk", "adaptive")
#: the innovation gate's scale: S (fixed) or S plus the innovation power S does not explain
GATE_MODES = ("fixed", "adaptive")
#: the measurement noise variance: as stated (R), or estimated online with R as its prior
NOISE_MODES = ("stated", "estimated")

#: the parameters' random-walk spread, relative to their nominal values (p1..p5, b1..b4): the
#: inertias and gravity (a payload) move most, I4 (p5) least, the friction in between
PARAMETER_SPREAD = (0.5, 0.5, 0.5, 0.8, 0.3, 0.5, 0.5, 0.5, 0.5)


def discretize(A, Ts: float):
    """Phi = exp(A Ts), to second order: I + A Ts + (A Ts)^2 / 2 (what the kernel uses)."""
    At = A * Ts
    return np.eye(A.shape[0]) + At + 0.5 * At @ At


@weak_callbacks  # no cycle through C++ that the collector cannot free (release.py)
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
    the quill's gravity, is updated (the others would learn the noise). The controller is given
    theta_c (output ``theta_hat``):
    nominal + the garrote of (theta - nominal) at ``significance`` standard deviations of the
    filter's own covariance, so the nominal model is kept until the data move a parameter
    beyond its noise (nominal tracking needs the model to ~1e-5 relative); while blind (a
    dropout) the prediction uses theta_c as well.

    Beyond the model class (issue #22; the default ``hinf`` uses all three): with
    ``force_model="adaptive"`` the forces are an integrated random walk (d' = dd, dd' = w, so z
    gains dd (4) after d) whose intensity lambda_j follows the innovations: quiet on the nominal
    robot, fast when a force the model lacks appears (an external torque, friction, a payload, a
    delay's effect); ``force_q`` is its base jerk intensity in acceleration units,
    ``force_rate_prior`` the prior of dd; ``noise="estimated"`` estimates the measurement
    variance per channel online (R is then only its prior); ``gate_mode="adaptive"`` widens
    the gate by the innovation power S does not explain, so a growing disturbance is not gated
    as a spike. ``adaptive`` overrides the constants of
    :data:`scara_drake.kernels.hinf_filter.ADAPTIVE_DEFAULTS`; the recursion is
    :func:`scara_drake.kernels.hinf_filter.step`'s. :meth:`noise_variance` and
    :meth:`force_intensity_factor` read the online estimates from a context.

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
    period); outputs ``x_hat`` (8, x(k) at t_k in Drake's [q; v]: direct feedthrough from y
    and u; the filter's own state is in the paper's order, eq. 11, where its equations are),
    ``theta_hat`` (9, theta_c; the nominal parameters without ``parameters``) and ``d_hat``
    (4; zeros without ``forces``), and ``estimate`` (21), the three stacked. The sample is
    computed once, by one call of :func:`scara_drake.kernels.hinf_filter.step` (the package's one
    implementation of the recursion), as the value of a fifth output, ``posterior``
    (:meth:`posterior_parts`: the memory stored by the update, whose head is x_hat, then
    theta_hat and d_hat), which the closed loop splits with a C++ Demultiplexer: one Python
    call per sample for the three estimates and the update.
    """

    def __init__(self, model, *, Ts: float = 1e-3, theta: float = 0.01, W=None, Q=None, R=None, x0=None,
                 P0=None, gate: float = 10.0, resync_after: int = 5, parameters: bool = False,
                 forces: bool = False, parameter_prior: float = 0.2, parameter_walk: float = 3e-4,
                 parameter_spread=PARAMETER_SPREAD, hold_nis: float = 30.0, partial: float = 0.7,
                 p_bounds=(0.2, 5.0), b_bounds=(0.2, 3.0), significance: float = 3.0, force_bandwidth: float = 300.0,
                 rest_speed: float = 1e-2,
                 force_prior=(1.0, 1.0, 25.0, 0.01), payload_prior_kg: float = 0.0, freeze_after: int = 0,
                 force_model: str = "random-walk", force_q: float = 1e-6, force_rate_prior: float = 1e4,
                 adapt: bool | None = None, gate_mode: str = "fixed", noise: str = "stated", adaptive=None,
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
        for key, value, choices in (("force_model", force_model, FORCE_MODELS), ("gate_mode", gate_mode, GATE_MODES),
                                    ("noise", noise, NOISE_MODES)):
            if value not in choices:
                raise ConfigError(f"{key} = {value!r}: choose one of {', '.join(choices)}")
        if not (np.isfinite(force_q) and force_q > 0 and np.isfinite(force_rate_prior) and force_rate_prior > 0):
            raise ConfigError(f"force_q = {force_q!r}, force_rate_prior = {force_rate_prior!r}: must be finite and > 0")
        adaptive = dict(adaptive or {})
        unknown = sorted(set(adaptive) - set(hinf_filter.ADAPTIVE_DEFAULTS))
        if unknown:
            raise ConfigError(f"adaptive: unknown key(s) {', '.join(unknown)}; it takes "
                              f"{', '.join(hinf_filter.ADAPTIVE_DEFAULTS)}")
        for key, value in adaptive.items():
            if not (np.isfinite(value) and value > 0):
                raise ConfigError(f"adaptive.{key} = {value!r}: must be finite and > 0")
        self.force_model = force_model
        self.irw = force_model == "adaptive"
        self.adapt = self.irw if adapt is None else bool(adapt)
        self.gate_mode, self.noise = gate_mode, noise
        self.model = model
        self.Ts = float(Ts)
        self.theta = float(theta)
        self.parameters, self.forces = bool(parameters), bool(forces)
        self.nf = (8 if self.irw else 4) if self.forces else 0  # d (4), and its rate dd (4) when adaptive
        self.n = n = 8 + self.nf + 9 * self.parameters
        self.d_slice = slice(8, 12) if self.forces else None
        start = 8 + self.nf
        self.theta_slice = slice(start, start + 9) if self.parameters else None
        self.theta_nominal = np.asarray(model.theta_params, dtype=float).copy()

        # process noise per step: mostly on the velocities (unmodelled accelerations)
        q_x = np.tile([1e-10, 1e-4], 4) * self.Ts if Q is None else Q
        p0_x = (np.tile([1e-10, 1e-8], 4) if self.parameters else np.tile([1e-4, 1e-2], 4)) if P0 is None else P0
        Qx = as_weight_matrix(q_x, 8, "KF Q", allow_semidefinite=True)
        P0x = as_weight_matrix(p0_x, 8, "P0")
        blocks_q, blocks_p = [Qx], [P0x]
        self.force_intensity = np.zeros(4)
        if self.forces:
            minv = np.diag(model.mass_matrix_inverse(model.params.q_mid))
            prior = np.diag(np.broadcast_to(np.asarray(force_prior, float), (4,)))
            if self.irw:
                # integrated random walk: jerk PSD force_q in acceleration units, in torque units
                # through the mass at mid-range (per joint: q_j = force_q / (M^-1)_jj^2)
                qj = force_q / minv**2
                self.force_intensity = qj
                Ts_ = self.Ts
                blocks_q.append(np.block([[np.diag(qj * Ts_**3 / 3), np.diag(qj * Ts_**2 / 2)],
                                          [np.diag(qj * Ts_**2 / 2), np.diag(qj * Ts_)]]))
                blocks_p.append(np.block([[prior, np.zeros((4, 4))],
                                          [np.zeros((4, 4)), np.diag(force_rate_prior / minv**2)]]))
            else:
                # bandwidth w of the random walk: q_d = 1e-7 w^2 / (M^-1)_jj^2 per step at mid-range
                self.force_intensity = 1e-7 * force_bandwidth**2 / minv**2 / self.Ts
                blocks_q.append(np.diag(1e-7 * force_bandwidth**2 / minv**2))
                blocks_p.append(prior)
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
        # one state vector: the kernel's memory (hinf_filter.memory_layout)
        self.Counters = namedview("KfCounters", KF_COUNTERS)
        self._slices, offset = {}, 0
        for key, size in hinf_filter.memory_layout(n).items():
            self._slices[key] = slice(offset, offset + size)
            offset += size
        self._msize = offset
        memory = np.zeros(offset)
        memory[self._slices["z"]] = z0
        memory[self._slices["P"]] = self.P0.ravel()
        memory[self._slices["y_last"]] = np.nan
        memory[self._slices["lam"]] = 1.0
        memory[self._slices["R"]] = np.diag(self.Rn)
        memory[self._slices["y_hist"]] = np.nan
        self._y = self.DeclareVectorInputPort("y", 4)
        self._u = self.DeclareVectorInputPort("u", 4)
        self._memory = self.DeclareDiscreteState(memory)
        lo, hi = self.theta_bounds
        self._cfg = hinf_filter.config(n, self.forces, self.parameters, model.params.g, self.Ts, self.theta, self.gate,
                                       self.resync_after, self.hold_nis, self.partial, self.significance,
                                       self.freeze_after, self.rest_speed, self.theta_nominal, lo, hi, self.Qn,
                                       self.Rn, self.W, self.P0, irw=self.irw, adapt=self.adapt and self.forces,
                                       gate_adaptive=gate_mode == "adaptive", adapt_R=noise == "estimated",
                                       force_intensity=self.force_intensity, **adaptive)
        self._step = kernels().kf_step
        edges = np.cumsum([0, *self.posterior_parts().values()])
        self._parts = {name: slice(a, b) for name, a, b in zip(self.posterior_parts(), edges[:-1], edges[1:])}
        tickets = {self.xd_ticket(), self._y.ticket(), self._u.ticket()}
        for name, size in ESTIMATE_PARTS.items():
            self.DeclareVectorOutputPort(name, BasicVector(size), functools.partial(self._posterior_part, name),
                                         prerequisites_of_calc=tickets)
        self.DeclareVectorOutputPort("estimate", BasicVector(ESTIMATE_SIZE), self._calc_estimate,
                                     prerequisites_of_calc=tickets)
        # the sample is the value of the ``posterior`` port (Drake caches output ports): a loop
        # splits it with a C++ Demultiplexer, one Python call per sample for every estimate
        self._posterior = self.DeclareVectorOutputPort(
            "posterior", BasicVector(hinf_filter.out_size(n)), self._calc_posterior, prerequisites_of_calc=tickets)
        self.DeclarePeriodicDiscreteUpdateEvent(period_sec=self.Ts, offset_sec=0.0, update=self._update)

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

    def check_theta(self, x, u=None, steps: int = 2000):
        """Raise :class:`ThetaTooLargeError` if theta violates the positivity condition of
        section 5.2 while the 8-state covariance converges at a fixed linearization (x, u)."""
        if self.theta == 0:
            return
        u = np.zeros(4) if u is None else u
        A, B = self.model.jacobians(np.asarray(x, float), np.asarray(u, float))
        # the filter's own state: x and the forces (d, and dd when adaptive) whose uncertainty
        # feeds x's; the parameters held (no motion at rest)
        k = 8 + self.nf
        F = np.zeros((k, k))
        F[:8, :8] = A
        if self.forces:
            F[:8, 8:12] = B
            if self.irw:
                F[8:12, 12:16] = np.eye(4)
        Phi = discretize(F, self.Ts)
        CtRinvC = self.C[:, :k].T @ np.linalg.inv(self.Rn) @ self.C[:, :k]
        P, Qn, W = self.P0[:k, :k].copy(), self.Qn[:k, :k], self.W[:k, :k]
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

    # ---------------------------------------------------------------- Drake plumbing
    def _view(self, memory) -> dict:
        return {key: memory[s] for key, s in self._slices.items()}

    def _calc_posterior(self, context, output):
        self._step(self._cfg, context.get_discrete_state_vector().value(), self._y.Eval(context),
                   self._u.Eval(context), output.get_mutable_value())

    def posterior_parts(self) -> dict:
        """The ``posterior`` port's layout: name -> size, in order: the memory the update
        stores (its state z in the paper's order), then the three estimates of the ports
        (``x_hat`` in Drake's [q; v])."""
        return {"memory": self._msize, "theta_hat": 9, "d_hat": 4, "x_hat": 8}

    def _posterior_part(self, name, context, output):
        output.SetFromVector(self._posterior.Eval(context)[self._parts[name]])

    def _calc_estimate(self, context, output):
        out = self._posterior.Eval(context)
        output.get_mutable_value()[:] = np.concatenate([out[self._parts[name]] for name in ESTIMATE_PARTS])

    def _update(self, context, discrete_state):
        discrete_state.set_value(0, self._posterior.Eval(context)[:self._msize])

    def step(self, memory, y, u) -> np.ndarray:
        """One sample outside Drake: the ``posterior`` value (:func:`scara_drake.kernels.hinf_filter.step`)
        for the stored ``memory``, y(t_k) and the torque of the last period."""
        out = np.empty(hinf_filter.out_size(self.n))
        f = np.ascontiguousarray
        self._step(self._cfg, f(memory, float), f(y, float), f(u, float), out)
        return out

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

    def noise_variance(self, context) -> np.ndarray:
        """The measurement noise variance per channel the filter uses now (estimated online
        with ``noise="estimated"``, else the stated R's diagonal)."""
        return self._view(context.get_discrete_state(self._memory).get_value())["R"].copy()

    def force_intensity_factor(self, context) -> np.ndarray:
        """lambda per joint: the factor the adaptation applies to the force noise (1: quiet)."""
        return self._view(context.get_discrete_state(self._memory).get_value())["lam"].copy()

    def counters(self, context) -> dict:
        values = self._view(context.get_discrete_state(self._memory).get_value())["counters"]
        return {name: int(v) for name, v in zip(KF_COUNTERS, values)}


def _block_diag(blocks) -> np.ndarray:
    n = sum(b.shape[0] for b in blocks)
    out = np.zeros((n, n))
    i = 0
    for b in blocks:
        k = b.shape[0]
        out[i:i + k, i:i + k] = b
        i += k
    return out
