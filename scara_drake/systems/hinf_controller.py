"""The nonlinear H-infinity controller of the paper (sections 3-4) as a Drake LeafSystem."""

from __future__ import annotations

import numpy as np
from pydrake.systems.framework import LeafSystem

from scara_drake.riccati import (
    HinfRiccatiSolver,
    RiccatiError,
    hinf_gain,
    min_feasible_rho,
    solve_hinf_riccati,
)
from scara_drake.state import split

#: Counters kept in the controller's discrete state (reported in metrics.json).
HINF_COUNTERS = ("updates", "riccati_failures", "nonfinite_outputs", "saturated_updates")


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


class NonlinearHinfController(LeafSystem):
    """u = u_ff - K (x_hat - x_ref), K = R^-1 B^T P re-solved every sampling period.

    At every period Ts the model is linearized at the operating point
    (x_hat(t), u(t - Ts)) with ``ScaraModel.jacobians`` (eq. 16-17, section 4.2), the
    Riccati equation (82)/(90) is solved for P, and the torque is held until the next
    update (zero-order hold; ``DeclareStateOutputPort``, so no direct feedthrough).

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
    kept and ``riccati_failures`` counted; a non-finite torque is replaced by the last
    finite one and counted; torques are clamped to ``u_limit`` (default: the URDF effort
    limits, which the plant enforces anyway) so the next linearization point is the
    torque really applied.
    """

    def __init__(self, model, *, Q=None, R=None, rho=None, L=None, Ts: float = 1e-3,
                 law: str = "feedforward", riccati_method: str = "scipy", warm_start: bool = True,
                 u_limit=None, u0=None, actuated=(True, True, True, True), tracked=(True,) * 8,
                 feedforward_midpoint: bool = True, feedforward: bool | None = None):
        super().__init__()
        self.set_name("hinf_controller")
        if not (np.isfinite(Ts) and Ts > 0):
            raise ValueError(f"Ts = {Ts!r}: the sampling period must be > 0")
        if feedforward is not None:  # the boolean spelling: feedforward=False is the printed law
            law = "feedforward" if feedforward else "paper"
        if law not in ("paper", "feedforward"):
            raise ValueError(f"law = {law!r}: must be 'paper' or 'feedforward'")
        self.model = model
        self.actuated = np.asarray(actuated, dtype=bool)
        if self.actuated.shape != (4,) or not self.actuated.any():
            raise ValueError(f"actuated = {actuated!r}: four booleans, at least one True")
        m = int(self.actuated.sum())
        self.tracked = np.asarray(tracked, dtype=bool)
        if self.tracked.shape != (8,) or not self.tracked.any():
            raise ValueError(f"tracked = {tracked!r}: eight booleans, at least one True")
        n = int(self.tracked.sum())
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
        self.Ts = float(Ts)
        self.law = law
        self.riccati_method = riccati_method
        limit = model.params.effort_limit if u_limit is None else u_limit
        self.u_limit = np.broadcast_to(np.asarray(limit, dtype=float), (4,)).copy()

        self._x_hat = self.DeclareVectorInputPort("x_hat", 8)
        self._x_ref = self.DeclareVectorInputPort("x_ref", 8)
        self._a_ref = self.DeclareVectorInputPort("a_ref", 4)
        u0 = np.zeros(4) if u0 is None else np.asarray(u0, dtype=float)
        self._u = self.DeclareDiscreteState(u0)
        self._V = self.DeclareDiscreteState(1)
        self._K = self.DeclareDiscreteState(n * m)
        self._P = self.DeclareDiscreteState(n * n)
        self._stats = self.DeclareDiscreteState(len(HINF_COUNTERS))
        self._full = bool(self.tracked.all() and self.actuated.all())
        self.feedforward_midpoint = bool(feedforward_midpoint)
        self._a_prev = self.DeclareDiscreteState(4)  # a_ref of the previous update
        self.DeclareStateOutputPort("u", self._u)
        self.DeclareStateOutputPort("V", self._V)
        self.DeclarePeriodicDiscreteUpdateEvent(period_sec=self.Ts, offset_sec=0.0, update=self._update)

    # ---------------------------------------------------------------- configuration
    def check_feasible(self, x, u=None, max_pole_ts: float = 0.5):
        """Raise a clear error if the controller cannot work at state ``x``.

        Raises :class:`RiccatiError` (with the smallest feasible rho) when eq. (82) has no
        stabilizing solution, and ``ValueError`` when the fastest closed-loop pole p gives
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
        if fastest * self.Ts > max_pole_ts:
            raise ValueError(
                f"the fastest closed-loop pole ({fastest:.4g} rad/s) times Ts = {self.Ts:g} s is "
                f"{fastest * self.Ts:.3g} > {max_pole_ts}: the sampled loop would be unstable; "
                "increase R (the input weight r), lower Q or shorten Ts")
        return fastest

    def _reduced(self, A, B):
        """A, B restricted to the tracked states and the existing actuators."""
        if self._full:
            return A, B
        t = self.tracked
        return A[np.ix_(t, t)], B[np.ix_(t, self.actuated)]

    def counters(self, context) -> dict:
        """The run-time counters from this system's (sub)context."""
        values = context.get_discrete_state(self._stats).get_value()
        return {name: int(v) for name, v in zip(HINF_COUNTERS, values)}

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
    def _update(self, context, discrete_state):
        x_hat = self._x_hat.Eval(context)
        x_ref = self._x_ref.Eval(context)
        u_prev = context.get_discrete_state(self._u).get_value()
        stats = context.get_discrete_state(self._stats).get_value().copy()
        stats[0] += 1
        n = int(self.tracked.sum())
        K = context.get_discrete_state(self._K).get_value().reshape(-1, n)
        P = context.get_discrete_state(self._P).get_value().reshape(n, n)
        if np.all(np.isfinite(x_hat)):
            # operating point (x(t), u(t - Ts)); an absent actuator is an absent column of B
            A, B = self._reduced(*self.model.jacobians(x_hat, u_prev))
            try:
                P = self.solver.solve(A, B, P if P.any() else None)
                K = self.solver.gain(B, P)
            except RiccatiError:
                stats[1] += 1  # keep the last valid gain
        else:
            stats[1] += 1
        e = (x_hat - x_ref)[self.tracked]
        u = np.zeros(4)
        u[self.actuated] = -K @ e
        a_ref = self._a_ref.Eval(context)
        if self.law == "feedforward":
            a_prev = None
            if self.feedforward_midpoint:
                # the first update has no previous sample: take a constant acceleration
                a_prev = context.get_discrete_state(self._a_prev).get_value() if stats[0] > 1 else a_ref
            u[self.actuated] += self.feedforward(x_ref, a_ref, a_prev)[self.actuated]
        if not np.all(np.isfinite(u)):
            stats[2] += 1
            u = u_prev.copy() if np.all(np.isfinite(u_prev)) else np.zeros(4)
        clipped = np.clip(u, -self.u_limit, self.u_limit)
        if np.any(clipped != u):
            stats[3] += 1
        with np.errstate(all="ignore"):  # a diverged estimate gives inf here; it is replaced below
            V = 0.5 * e @ P @ e
        discrete_state.get_mutable_vector(self._u).SetFromVector(clipped)
        discrete_state.get_mutable_vector(self._V).SetFromVector([V if np.isfinite(V) else 0.0])
        discrete_state.get_mutable_vector(self._K).SetFromVector(K.ravel())
        discrete_state.get_mutable_vector(self._P).SetFromVector(P.ravel())
        discrete_state.get_mutable_vector(self._stats).SetFromVector(stats)
        discrete_state.get_mutable_vector(self._a_prev).SetFromVector(a_ref)
