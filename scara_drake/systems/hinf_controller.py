"""The nonlinear H-infinity controller of the paper (sections 3-4) as a Drake LeafSystem."""

from __future__ import annotations

import numpy as np

from scara_drake.errors import ConfigError
from scara_drake.riccati import (
    HinfRiccatiSolver,
    RiccatiError,
    hinf_gain,
    min_feasible_rho,
    solve_hinf_riccati,
)
from scara_drake.state import split
from scara_drake.systems.held_torque import HeldTorqueController, check_sampled_pole


def default_hinf_weights(model, omega: float = 10.0, q_position: float = 100.0, q_velocity: float = 1.0):
    """Default (Q, R, rho) that work on all eight setpoint tests.

    Q = diag(q_position, q_velocity, ...) per joint. A scalar r cannot serve all joints:
    the wrist (I4 ~ 1e-3 kg m^2) is ~500 times lighter than the shoulder, and with
    r = 0.01, Q = 10 I the fastest pole is ~2e4 rad/s, beyond a 1 ms sampled loop.
    For theta'' = M^-1 u the paper's Riccati equation (input weight r/2, eq. 82) gives a
    double integrator of natural frequency (2 q_position / r)^(1/4) per joint when
    B R^-1 B^T is the identity on the velocities; so

        R = (2 q_position / omega^4) M^-T M^-1   at mid-range joint positions,

    which gives every joint natural frequency ``omega`` there (measured over the
    workspace: closed-loop poles between 1.7 and 35 rad/s, |p| Ts < 0.04 at Ts = 1 ms).
    rho = 2 sqrt(max Q_ii): with L = I the smallest feasible rho is ~sqrt(max Q_ii)
    (measured 1.03, 3.17, 10.0, 31.6 for Q = 1, 10, 100, 1000 times I).
    """
    minv = model.mass_matrix_inverse(model.params.q_mid)
    R = 2.0 * q_position / omega**4 * (minv.T @ minv)
    Q = np.tile([q_position, q_velocity], 4)
    rho = 2.0 * np.sqrt(max(q_position, q_velocity))
    return Q, 0.5 * (R + R.T), rho


class NonlinearHinfController(HeldTorqueController):
    """u = u_ff - K (x_hat - x_ref), K = R^-1 B^T P re-solved every sampling period.

    At every period Ts the model is linearized at the operating point
    (x_hat(t), u(t - Ts)) with ``ScaraModel.jacobians`` (eq. 16-17, section 4.2), the
    Riccati equation (82)/(90) is solved for P, and the torque is held until the next
    update (zero-order hold, :class:`~scara_drake.systems.held_torque.HeldTorqueController`).

    Control laws (``law``, or equivalently ``feedforward=True/False``):
        * ``"paper"``: u = -K e, eq. (81)/(91) exactly as printed;
        * ``"feedforward"`` (default): u = u_ref - K e with u_ref = M(q_d) q_d'' + C + G + d~
          along the reference, evaluated at the middle of the hold interval
          (``feedforward_midpoint``, see :meth:`feedforward`). The paper's derivation
          (eq. 72-76) assumes the reference is produced by an input u*
          (x_d' = A x_d + B u* + d2); without it the feedback alone
          must hold the quill against gravity and it sags by ~p4 g / K (docs/ERRATA.md E20).

    Input ports: ``x_hat`` (8, paper order), ``x_ref`` (8), ``a_ref`` (4, reference joint
    accelerations, used by the feedforward law).
    Output ports: ``u`` (4), ``V`` (1, the Lyapunov function V = 1/2 e^T P e, eq. 85).

    Under-actuation (the paper's claim (i)): ``actuated`` selects the inputs that exist;
    B keeps only their columns, R is their weight, and the absent ones output 0.
    ``tracked`` selects the states in the error e and the Riccati equation: a state whose
    mode is uncontrollable (the wrist angle without its motor) must be left out, since
    no stabilizing P exists otherwise (docs/ERRATA.md E23).

    Run-time safety: if the Riccati equation has no valid solution the last valid gain is
    kept and ``riccati_failures`` counted; the base class guards against non-finite torques
    and clamps to ``u_limit`` (default: the URDF effort limits), so the next linearization
    point is the torque really applied. The gain K and the solution P are the law's state
    (:meth:`gain_and_solution`).
    """

    COUNTERS = HeldTorqueController.COUNTERS + ("riccati_failures",)

    def __init__(self, model, *, Q=None, R=None, rho=None, L=None, Ts: float = 1e-3,
                 law: str = "feedforward", riccati_method: str = "scipy", warm_start: bool = True,
                 u_limit=None, u0=None, actuated=(True, True, True, True), tracked=(True,) * 8,
                 feedforward_midpoint: bool = True, feedforward: bool | None = None,
                 name: str = "hinf_controller"):
        if feedforward is not None:  # the boolean spelling: feedforward=False is the printed law
            law = "feedforward" if feedforward else "paper"
        if law not in ("paper", "feedforward"):
            raise ConfigError(f"law = {law!r}: must be 'paper' or 'feedforward'")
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
        dQ, dR, drho = default_hinf_weights(model)
        dR = dR[np.ix_(self.actuated, self.actuated)]
        dQ = dQ[self.tracked]
        if L is None:
            L = np.eye(n)
        # Weights are validated once, here; the per-step solver warm-starts from the last P.
        self.solver = HinfRiccatiSolver(dQ if Q is None else Q, dR if R is None else R,
                                        drho if rho is None else rho, L, n=n, m=m, fallback=riccati_method,
                                        warm_start=warm_start)
        self.Q, self.R, self.rho, self.L = self.solver.Q, self.solver.R, self.solver.rho, self.solver.L
        self.law_name = law
        self.riccati_method = riccati_method
        self.feedforward_midpoint = bool(feedforward_midpoint)
        self._full = bool(self.tracked.all() and self.actuated.all())

    # ---------------------------------------------------------------- configuration
    def check_feasible(self, x, u=None, max_pole_ts: float = 0.5):
        """Raise a clear error if the controller cannot work at state ``x``.

        Raises :class:`RiccatiError` (with the smallest feasible rho) when eq. (82) has no
        stabilizing solution, and ``ConfigError`` when the fastest closed-loop pole p gives
        |p| Ts > ``max_pole_ts``: a loop sampled at Ts cannot follow it. Returns the
        fastest pole magnitude [rad/s].
        """
        u = np.zeros(4) if u is None else u
        A, B = self._reduced(*self.model.jacobians(np.asarray(x, float), np.asarray(u, float)))
        try:
            P = solve_hinf_riccati(A, B, self.Q, self.R, self.rho, self.L, method=self.riccati_method)
        except RiccatiError as err:
            try:
                rho_min = min_feasible_rho(A, B, self.Q, self.R, self.L)
                hint = f"; the smallest feasible rho at the initial state is {rho_min:.4g}"
            except RiccatiError:
                hint = "; no rho up to 1e4 is feasible"
            raise RiccatiError(f"{err}{hint}") from err
        K = hinf_gain(B, self.R, P)
        fastest = float(np.abs(np.linalg.eigvals(A - B @ K)).max())
        return check_sampled_pole(fastest, self.Ts, max_pole_ts,
                                  "increase R (the input weight r), lower Q or shorten Ts")

    def _reduced(self, A, B):
        """A, B restricted to the tracked states and the existing actuators."""
        if self._full:
            return A, B
        t = self.tracked
        return A[np.ix_(t, t)], B[np.ix_(t, self.actuated)]

    def gain_and_solution(self, context):
        """(K, P) of the last update, from this system's (sub)context."""
        n, m = self._n, self._m
        law = self.law_state(context)
        return law[:n * m].reshape(m, n), law[n * m:].reshape(n, n)

    def feedforward(self, x_ref, a_ref, a_prev=None):
        """u_ref = M(q_d) q_d'' + C(q_d, q_d') + G + d~(q_d') along the reference.

        With ``a_prev`` (the reference acceleration one period earlier) the reference is
        extrapolated to the middle of the hold interval, t_k + Ts/2: the torque computed
        at t_k is applied over [t_k, t_k + Ts), and evaluating it at t_k would lag the
        reference by half a sample (measured on setpoint3 without noise: 2nd-half RMSE
        7e-5 rad at t_k, 7e-7 rad at the midpoint).
        """
        q_d, v_d = split(x_ref)
        if a_prev is None:
            return self.model.inverse_dynamics(q_d, v_d, a_ref)
        h = 0.5 * self.Ts
        a_mid = a_ref + 0.5 * (a_ref - a_prev)
        return self.model.inverse_dynamics(q_d + h * v_d + 0.5 * h * h * a_ref, v_d + h * a_ref, a_mid)

    # ---------------------------------------------------------------- the update
    def law(self, x_hat, x_ref, a_ref, a_prev, u_prev, law_state, counters):
        """Relinearize at (x_hat, u_prev), solve eq. (82) warm-started from the last P, and
        apply u = [u_ref] - K e (the error e at t_k, the feedforward at the midpoint)."""
        n, m = self._n, self._m
        K = law_state[:n * m].reshape(m, n)
        P = law_state[n * m:].reshape(n, n)
        if np.all(np.isfinite(x_hat)):
            # operating point (x(t), u(t - Ts)); an absent actuator is an absent column of B
            A, B = self._reduced(*self.model.jacobians(x_hat, u_prev))
            try:
                P_new = self.solver.solve(A, B, P if P.any() else None)
                K[:] = self.solver.gain(B, P_new)
                P[:] = P_new
            except RiccatiError:
                counters.riccati_failures += 1  # keep the last valid gain
        else:
            counters.riccati_failures += 1
        e = (x_hat - x_ref)[self.tracked]
        u = np.zeros(4)
        u[self.actuated] = -K @ e
        if self.law_name == "feedforward":
            # the first update has no previous sample: a constant acceleration is assumed
            a_mid = (a_ref if a_prev is None else a_prev) if self.feedforward_midpoint else None
            u[self.actuated] += self.feedforward(x_ref, a_ref, a_mid)[self.actuated]
        return u, 0.5 * e @ P @ e
