"""The nonlinear H-infinity controller of the paper (sections 3-4) as a Drake LeafSystem."""

from __future__ import annotations

import numpy as np

from scara_drake.base.errors import ConfigError
from scara_drake.base.state import POSITION_INDICES, VELOCITY_INDICES, join, split
from scara_drake.control.held_torque import HeldTorqueController, check_sampled_pole
from scara_drake.control.riccati import (
    PRINTED_INPUT_FACTOR,
    HinfRiccatiSolver,
    RiccatiError,
    min_feasible_rho,
    solve_hinf_riccati,
    validate_hinf_solution,
)
from scara_drake.control.tuning import CONSISTENT, RHO_MARGIN, acceleration_weight, hinf_tuning
from scara_drake.kernels.compiled import kernels
from scara_drake.kernels.laws import NONFINITE_STATE, RHO_BACKOFFS, RICCATI_FAILURES
from scara_drake.kernels.newton_kleinman import ACCEPTED, VALIDATE

#: the velocity rows of x: B = E M^-1 (eq. 10, corrected: ERRATA E7)
E_VELOCITY = np.zeros((8, 4))
E_VELOCITY[VELOCITY_INDICES, np.arange(4)] = 1.0
DESIGNS = ("consistent", "printed")
#: the disturbance channel rho bounds: the paper's L = I on the 8 states (eq. 84), or the
#: torque channel (w a generalized force: L = the velocity rows, acceleration-normalized)
CHANNELS = ("states", "torque")
#: where the model is linearized: the paper's (x(t), u(t - Ts)), or (x(t), u_ref) (ERRATA E27)
OPERATING_POINTS = ("previous", "reference")


def default_hinf_weights(model, omega: float = 10.0, q_position: float = 100.0, q_velocity: float = 1.0):
    """The weights of the printed design (``design="printed"``, the ``hinf-printed`` controller):
    (Q, R, rho) with Q = diag(q_position, q_velocity) per joint,

        R = (2 q_position / omega^4) M^-T M^-1   at mid-range joint positions,

    which with the printed eq. (82) (input weight r/2) gives a double integrator of natural
    frequency ``omega`` per joint for the gain K = 2 R^-1 B^T P, i.e. omega / sqrt(2) (~7.1
    rad/s) for the gain (81) applies, K = R^-1 B^T P (ERRATA E26), and rho = 2 sqrt(max Q_ii)
    (the smallest feasible is ~sqrt(max Q_ii)). A scalar r cannot serve all joints: the wrist
    (I4 ~ 1e-3 kg m^2) is ~500 times lighter than the shoulder.
    """
    minv = model.mass_matrix_inverse(model.params.q_mid)
    R = 2.0 * q_position / omega**4 * (minv.T @ minv)
    Q = np.tile([q_position, q_velocity], 4)
    rho = 2.0 * np.sqrt(max(q_position, q_velocity))
    return Q, 0.5 * (R + R.T), rho


class NonlinearHinfController(HeldTorqueController):
    """u = u_ref - K (x_hat - x_ref), K re-solved every sampling period from eq. (82)/(90).

    At every period Ts the model is linearized at an operating point (x_hat(t), u_op) with
    ``ScaraModel.jacobians`` (eq. 16-17), the Riccati equation is solved for
    P (warm-started Newton-Kleinman from the last period's P, certified, else the cold solver:
    the sign function, scipy where that fails),
    and the torque is held until the next update (zero-order hold,
    :class:`~scara_drake.control.held_torque.HeldTorqueController`). With an estimator that
    estimates the robot's parameters (``theta_hat``) or disturbance forces (``d_hat``), the
    linearization, the gain and the feedforward use the model at the estimate and the torque
    is reduced by d_hat.

    ``design="consistent"`` (default, the ``hinf`` controller): the Riccati equation of the
    cost (80) itself,

        A^T P + P A + Q - P (B R^-1 B^T - L L^T / rho^2) P = 0,   K = R^-1 B^T P

    (the printed eq. (82) has 2 B R^-1 B^T: the equation of the input weight R/2, whose own
    gain is twice the one eq. (81) applies; ERRATA E26). R(q) = M(q)^-T M(q)^-1 is scheduled
    every period, so B R^-1 B^T = E E^T (the velocity rows) and K = M(q_hat) E^T P: the
    design acts on the acceleration-normalized plant, and the loop has the same bandwidth in
    every configuration and for every parameter estimate. Q, rho: :mod:`scara_drake.control.tuning`
    (per joint wn = ``bandwidth`` rad/s, default 10, zeta = 1 at mid-range; rho = 1.2 x the
    smallest rho feasible along the eight references, scaled with rho_min at another
    bandwidth; the ``hinf`` controller runs at 20). Where eq. (82) has no solution at rho (fast motion raises
    rho_min through the Coriolis terms), the period is solved at ``rho_backoff`` x rho in turn
    (counted as ``rho_backoffs``) instead of keeping a stale gain; only when every one fails is
    the last gain kept (``riccati_failures``).

    ``channel``: the disturbance channel rho bounds: ``"states"`` (the paper's L = I on the 8
    states, eq. 84) or ``"torque"`` (L = the velocity rows: w a generalized force in the
    acceleration-normalized coordinates; rho then defaults to 1.2 x its own smallest feasible
    value at mid-range, 1.0 for this robot). ``scara-drake attenuation`` checks the resulting
    H-infinity norm, with the true state and through the filter (:mod:`scara_drake.studies.hinf_norms`).

    ``design="printed"`` (the ``hinf-printed`` controller, with ``law="paper"``): eq. (82) as
    printed, fixed R, the weights of :func:`default_hinf_weights`.

    ``operating_point``: ``"previous"`` is the paper's u_op = u(t - Ts) (section 4.2; the
    default of the printed design), ``"reference"`` (the default of the consistent design)
    u_op = u_ref, the torque of the reference on the estimated model. Linearizing at the
    torque just applied closes a one-sample loop u -> A -> K -> u that oscillates at the
    Nyquist frequency while the torque saturates (second difference of u up to 184 N m in the
    first 0.3 s of setpoint3 with a payload; ERRATA E27); at u_ref it is gone and the
    tracking is the same.

    Control laws (``law``, or ``feedforward=True/False``):
        * ``"paper"``: u = -K e, eq. (81)/(91) exactly as printed;
        * ``"feedforward"`` (default): u = u_ref - K e with u_ref = M(q_d) q_d'' + C + G + d~
          along the reference at the middle of the hold interval (``feedforward_midpoint``,
          :meth:`feedforward`). The paper's derivation (eq. 72-76) assumes the reference is
          produced by an input u*; without it the feedback alone must hold the quill against
          gravity and it sags by ~p4 g / K (ERRATA E20).

    Under-actuation (the paper's claim (i)): ``actuated`` selects the inputs that exist (B
    keeps their columns, R is fixed at mid-range, the absent ones output 0); ``tracked`` the
    states in the error and the Riccati equation: an uncontrollable mode (the wrist angle
    without its motor) must be left out (ERRATA E23).

    The law's state (:meth:`gain_and_solution`) holds K and P; V = 1/2 e^T P e (eq. 85).

    Every update is one call of :func:`scara_drake.kernels.laws.hinf_step` (linearization, warm
    Newton-Kleinman, certificate, law, guard); in the rare periods where the warm start does
    not certify a solution, Python decides (:meth:`_decide`: the eigenvalue validation, the
    cold solver (riccati_method), the rho back-offs) and :func:`scara_drake.kernels.laws.hinf_output`
    finishes the update.
    """

    COUNTERS = HeldTorqueController.COUNTERS + ("riccati_failures", "rho_backoffs")
    #: options whose default is None but whose value is a word (the registry checks the others are numbers)
    TEXT_OPTIONS = ("operating_point", "urdf")

    def __init__(self, model, *, design: str = "consistent", Q=None, R=None, rho=None, L=None, Ts: float = 1e-3,
                 law: str = "feedforward", rho_backoff=None, riccati_method: str = "auto",
                 warm_start: bool = True, u_limit=None, u0=None, actuated=(True, True, True, True),
                 tracked=(True,) * 8, feedforward_midpoint: bool = True, feedforward: bool | None = None,
                 operating_point: str | None = None, urdf=None, bandwidth: float | None = None,
                 channel: str = "states", name: str = "hinf_controller"):
        if feedforward is not None:  # the boolean spelling: feedforward=False is the printed law
            law = "feedforward" if feedforward else "paper"
        if law not in ("paper", "feedforward"):
            raise ConfigError(f"law = {law!r}: must be 'paper' or 'feedforward'")
        if design not in DESIGNS:
            raise ConfigError(f"design = {design!r}: must be one of {', '.join(DESIGNS)}")
        if operating_point is None:
            operating_point = "reference" if design == "consistent" else "previous"
        if operating_point not in OPERATING_POINTS:
            raise ConfigError(f"operating_point = {operating_point!r}: must be one of {', '.join(OPERATING_POINTS)}")
        self.operating_point = operating_point
        actuated_mask = np.asarray(actuated, dtype=bool)
        if actuated_mask.shape != (4,) or not actuated_mask.any():
            raise ConfigError(f"actuated = {actuated!r}: four booleans, at least one True")
        self.tracked = np.asarray(tracked, dtype=bool)
        if self.tracked.shape != (8,) or not self.tracked.any():
            raise ConfigError(f"tracked = {tracked!r}: eight booleans, at least one True")
        self._n, self._m = int(self.tracked.sum()), int(actuated_mask.sum())
        super().__init__(model, Ts=Ts, u_limit=u_limit, u0=u0, actuated=actuated, midpoint=feedforward_midpoint,
                         name=name, law_state_size=self._n * self._m + self._n * self._n)
        n, m = self._n, self._m
        self.design = design
        self.input_factor = CONSISTENT if design == "consistent" else PRINTED_INPUT_FACTOR
        self._full = bool(self.tracked.all() and self.actuated.all())
        # scheduled R (the acceleration-normalized design) needs every input
        self.scheduled = design == "consistent" and R is None and bool(self.actuated.all())
        if design == "consistent":
            tuning = hinf_tuning(model, urdf) if bandwidth is None else hinf_tuning(model, urdf, float(bandwidth))
            dQ, drho = np.asarray(tuning.Q, float), tuning.rho
            dR = acceleration_weight(model)
            backoff = (1.5, 3.0) if rho_backoff is None else tuple(rho_backoff)
        else:
            dQ, dR, drho = default_hinf_weights(model)
            backoff = () if rho_backoff is None else tuple(rho_backoff)
        dR = dR[np.ix_(self.actuated, self.actuated)]
        dQ = dQ[self.tracked]
        if channel not in CHANNELS:
            raise ConfigError(f"channel = {channel!r}: choose one of {', '.join(CHANNELS)}")
        if channel == "torque" and L is not None:
            raise ConfigError("channel = 'torque' sets L (the velocity rows): give L or the channel, not both")
        self.channel = channel
        if channel == "torque":
            # w a generalized force, in the acceleration-normalized coordinates of the scheduled
            # design (R = M^-T M^-1): it enters the velocity rows as M^-1 tau, i.e. L = E
            L = E_VELOCITY[np.ix_(self.tracked, np.ones(4, bool))] if not self._full else E_VELOCITY
        L = np.eye(n) if L is None else L
        Rw = np.eye(m) if self.scheduled else (dR if R is None else R)
        if rho is None and channel == "torque":
            # rho by the same rule as the states' channel: 1.2 x the smallest feasible at mid-range
            x_mid = join(self.model.params.q_mid, np.zeros(4))
            A_mid, B_mid = self.linearized(x_mid, self.model.inverse_dynamics(self.model.params.q_mid, np.zeros(4),
                                                                              np.zeros(4)))
            rho = RHO_MARGIN * min_feasible_rho(A_mid, B_mid, dQ if Q is None else Q, Rw, L,
                                                input_factor=self.input_factor)
        rho = drho if rho is None else rho

        def solver(r, warm):
            return HinfRiccatiSolver(dQ if Q is None else Q, Rw, r, L, n=n, m=m, fallback=riccati_method,
                                     warm_start=warm, input_factor=self.input_factor)

        # Weights are validated once, here; the per-step solver warm-starts from the last P.
        self.solver = solver(rho, warm_start)
        self.backoff = [solver(f * self.solver.rho, False) for f in backoff]
        self.Q, self.R, self.rho, self.L = self.solver.Q, self.solver.R, self.solver.rho, self.solver.L
        self.law_name = law
        self.riccati_method = riccati_method
        self.feedforward_midpoint = bool(feedforward_midpoint)
        self._scratch = np.zeros(2 * n * n + n * m + 1)
        self._hinf_step, self._hinf_output = kernels().hinf_step, kernels().hinf_output
        self.refresh()
        self._use_kernel(self._step)

    def refresh(self) -> None:
        """Pack the constants for the kernel again (after the solver's weights changed in place)."""
        s, n, m = self.solver, self._n, self._m
        head = [float(self.scheduled), float(self.operating_point == "reference"),
                float(self.law_name == "feedforward"),
                float(self.feedforward_midpoint), s.input_factor, s.newton_tol, s._Q_norm, s.max_newton,
                float(s.warm_start), self.model.params.g, self.Ts, n, m]
        tracked = np.zeros(8)
        tracked[:n] = np.flatnonzero(self.tracked)
        actuated = np.zeros(4)
        actuated[:m] = np.flatnonzero(self.actuated)
        parts = [np.array(head, float), tracked, actuated, self.actuated.astype(float), self.u_limit, s.Rinv,
                 s.LLt_rho2, s.Q]
        self._cfg = np.ascontiguousarray(np.concatenate([np.asarray(p, float).ravel() for p in parts]))
        self._packed = (s.LLt_rho2, s.warm_start, s.Q)

    def _step(self, x_hat, x_ref, a_ref, theta, d_hat, u, V, mem) -> int:
        """One update in place (u, V, mem): the kernel, and Python for the periods it leaves."""
        s = self.solver
        if self._packed[0] is not s.LLt_rho2 or self._packed[1] != s.warm_start or self._packed[2] is not s.Q:
            self.refresh()
        status = self._hinf_step(self._cfg, x_hat, x_ref, a_ref, theta, d_hat, u, V, mem, self._scratch)
        iterations = int(self._scratch[-1])
        if status == ACCEPTED:
            s.stats["newton"] += 1
            s.stats["newton_iterations"] += iterations
        elif status != NONFINITE_STATE:
            s.stats["newton_iterations"] += iterations
            self._decide(status, mem)
            self._hinf_output(self._cfg, x_hat, x_ref, a_ref, theta, d_hat, u, V, mem)
        return status

    def _decide(self, status, mem) -> None:
        """The periods the warm start leaves: validate Newton's P by eigenvalues, else the
        cold solver (riccati_method) at rho, else at each back-off rho (counted); if all fail the last gain is
        kept (a Riccati failure). K, P go into the memory."""
        n, m, sc, s = self._n, self._m, self._scratch, self.solver
        A, B = sc[:n * n].reshape(n, n).copy(), sc[n * n:n * n + n * m].reshape(n, m).copy()
        P = None
        if status == VALIDATE:
            P = sc[n * n + n * m:2 * n * n + n * m].reshape(n, n).copy()
            try:
                validate_hinf_solution(A, B, s.Q, s.R, s.rho, s.L, P, input_factor=s.input_factor)
                s.stats["newton"] += 1
            except RiccatiError:
                P = None
        if P is None:
            try:
                P = solve_hinf_riccati(A, B, s.Q, s.R, s.rho, s.L, method=s.fallback, input_factor=s.input_factor)
                s.stats["fallback"] += 1
            except RiccatiError:
                for solver in self.backoff:
                    try:
                        P = solver.solve(A, B)
                        mem[RHO_BACKOFFS] += 1.0
                        break
                    except RiccatiError:
                        continue
        if P is None:
            mem[RICCATI_FAILURES] += 1.0  # the last gain is kept
        else:
            mem[9:9 + m * n] = s.gain(B, P).ravel()
            mem[9 + m * n:9 + m * n + n * n] = P.ravel()

    # ---------------------------------------------------------------- the linearization
    def linearized(self, x, u, model=None):
        """(A, B) of the Riccati problem at (x, u): the Jacobians restricted to the tracked
        states and the existing actuators, with B = E (the velocity rows) for the scheduled
        design (the torque gain is then M(q) K)."""
        A, B = (model or self.model).jacobians(x, u)
        if self.scheduled:
            B = E_VELOCITY
        if self._full:
            return A, B
        t = self.tracked
        return A[np.ix_(t, t)], B[np.ix_(t, self.actuated)]

    def torque_gain(self, K, x, model=None):
        """The gain from the error to the torque: M(q) K for the scheduled design, else K."""
        if not self.scheduled:
            return K
        return (model or self.model).mass_matrix(np.asarray(x)[POSITION_INDICES]) @ K

    # ---------------------------------------------------------------- configuration
    def check_feasible(self, x, u=None, max_pole_ts: float = 0.5):
        """Raise a clear error if the controller cannot work at state ``x``.

        Raises :class:`RiccatiError` (with the smallest feasible rho) when eq. (82) has no
        stabilizing solution at rho, and ``ConfigError`` when the fastest closed-loop pole p
        gives |p| Ts > ``max_pole_ts``: a loop sampled at Ts cannot follow it. Returns the
        fastest pole magnitude [rad/s].
        """
        x = np.asarray(x, float)
        u = np.zeros(4) if u is None else u  # the first update's operating point: u(t - Ts) = u0 = 0
        A, B = self.linearized(x, np.asarray(u, float))
        try:
            P = solve_hinf_riccati(A, B, self.Q, self.R, self.rho, self.L, method=self.riccati_method,
                                   input_factor=self.input_factor)
        except RiccatiError as err:
            try:
                rho_min = min_feasible_rho(A, B, self.Q, self.R, self.L, input_factor=self.input_factor)
                hint = f"; the smallest feasible rho at the initial state is {rho_min:.4g}"
            except RiccatiError:
                hint = "; no rho up to 1e4 is feasible"
            raise RiccatiError(f"{err}{hint}") from err
        K = self.solver.gain(B, P)
        fastest = float(np.abs(np.linalg.eigvals(A - B @ K)).max())
        return check_sampled_pole(fastest, self.Ts, max_pole_ts,
                                  "increase R (the input weight r), lower Q or shorten Ts")

    def gain_and_solution(self, context):
        """(K, P) of the last update (K of the Riccati problem: the acceleration gain for the
        scheduled design), from this system's (sub)context."""
        n, m = self._n, self._m
        law = self.law_state(context)
        return law[:n * m].reshape(m, n), law[n * m:].reshape(n, n)

    def feedforward(self, x_ref, a_ref, a_prev=None, model=None):
        """u_ref = M(q_d) q_d'' + C(q_d, q_d') + G + d~(q_d') along the reference.

        With ``a_prev`` (the reference acceleration one period earlier) the reference is
        extrapolated to the middle of the hold interval, t_k + Ts/2 (:meth:`midpoint`): the
        torque computed at t_k is applied over [t_k, t_k + Ts), and evaluating it at t_k would
        lag the reference by half a sample (measured on setpoint3 without noise: 2nd-half RMSE
        7e-5 rad at t_k, 7e-7 rad at the midpoint).
        """
        m = model or self.model
        if a_prev is not None:
            _, x_ref, a_ref = self.midpoint(x_ref, x_ref, a_ref, a_prev, np.zeros(4), m)
        q_d, v_d = split(x_ref)
        return m.inverse_dynamics(q_d, v_d, a_ref)

    def control(self, x_hat, x_ref, a_ref, model=None):
        """The law with a gain solved afresh at x_hat (no warm start, no midpoint): for
        inspection (``closed_loop_jacobian``, ``tuning.joint_modes``)."""
        m = model or self.model
        u_op = m.inverse_dynamics(np.asarray(x_hat)[POSITION_INDICES], np.zeros(4), np.zeros(4))
        A, B = self.linearized(np.asarray(x_hat, float), u_op, m)
        P = solve_hinf_riccati(A, B, self.Q, self.R, self.rho, self.L, input_factor=self.input_factor)
        e = (np.asarray(x_hat) - np.asarray(x_ref))[self.tracked]
        u = np.zeros(4)
        u[self.actuated] = -self.torque_gain(self.solver.gain(B, P), x_hat, m) @ e
        if self.law_name == "feedforward":
            u[self.actuated] += self.feedforward(x_ref, a_ref, None, m)[self.actuated]
        return u, 0.5 * e @ P @ e
