"""The controllers the paper argues against (section 7, points (iii) and (v)), with the
ports of the H-infinity controller, and the base class they share with the flatness
controller (section 6).

* :class:`ComputedTorqueController` - PD in the outer loop on the inverse dynamics,
  u = M(q)(q_d'' - Kd e' - Kp e) + h(q, q');
* :class:`LqrController` - fixed gains from Drake's ``LinearQuadraticRegulator`` on the
  linearization (eq. 16-17) at one nominal point, plus gravity compensation;
* :class:`PdGravityController` - diagonal PD plus gravity compensation.

Here e = q - q_d, e' = q' - q_d' (joint space), h = C + G + d~ (eq. 1) and the state
x is in the paper's order (eq. 11).
"""

from __future__ import annotations

import numpy as np
from pydrake.systems.controllers import LinearQuadraticRegulator
from pydrake.systems.framework import LeafSystem

from scara_drake.state import join, split

#: Counters kept in the discrete state of every :class:`HeldTorqueController`.
HELD_COUNTERS = ("updates", "nonfinite_outputs", "saturated_updates")


def _diagonal_gain(value, name: str) -> np.ndarray:
    """A gain given as a scalar or 4 values -> 4 finite values > 0 (the diagonal)."""
    k = np.broadcast_to(np.asarray(value, dtype=float), (4,)).copy()
    if not np.all(np.isfinite(k)) or np.any(k <= 0):
        raise ValueError(f"{name} = {value!r}: the diagonal gains must be finite and > 0")
    return k


def mid_range_state(model) -> np.ndarray:
    """x at the middle of the joint ranges, at rest (the nominal point of the baselines)."""
    return join(model.params.q_mid, np.zeros(4))


class HeldTorqueController(LeafSystem):
    """Common part of the flatness and baseline controllers: the ports, the zero-order hold,
    clamping, the non-finite guard and the counters.

    Input ports ``x_hat`` (8, paper order), ``x_ref`` (8), ``a_ref`` (4); output ports ``u``
    (4) and ``V`` (1), both ``DeclareStateOutputPort``: the torque computed at t_k is held on
    [t_k, t_k + Ts), so there is no direct feedthrough. Subclasses implement
    :meth:`control`, ``(x_hat, x_ref, a_ref) -> (u, V)``.

    Run-time safety (as in the H-inf controller): a non-finite torque (e.g. from a
    non-finite estimate) is replaced by the last finite one and counted
    (``nonfinite_outputs``); a non-finite V keeps the last V; torques are clamped to
    ``u_limit`` (default: the URDF effort limits) and a clamped update is counted
    (``saturated_updates``). ``actuated`` zeroes the torques of absent actuators after the
    law is evaluated (it drops them; it does not redesign the law).

    ``midpoint`` (default True; cf. the H-inf controller's ``feedforward_midpoint``): the
    torque computed at t_k is applied over [t_k, t_k + Ts), so the law is evaluated at the
    middle of that interval, t_k + Ts/2 (:meth:`midpoint`): the reference is extrapolated
    with its derivatives, its acceleration linearly from the previous sample, and the
    estimate is predicted by the model with the torque held over the last period.
    Evaluated at t_k, the sampled loop lags by half a sample (measured on setpoint3 without
    noise, computed torque, 2nd-half RMSE of theta1: 5.2e-5 rad at t_k, 8.3e-7 rad at the
    midpoint). The first update, which has no previous sample, is evaluated at t_0.
    ``control`` is called with the shifted values.
    """

    COUNTERS = HELD_COUNTERS

    def __init__(self, model, *, Ts: float = 1e-3, u_limit=None, u0=None,
                 actuated=(True, True, True, True), midpoint: bool = True,
                 name: str = "controller"):
        super().__init__()
        self.set_name(name)
        if not (np.isfinite(Ts) and Ts > 0):
            raise ValueError(f"Ts = {Ts!r}: the sampling period must be > 0")
        self.model = model
        self.Ts = float(Ts)
        self.actuated = np.asarray(actuated, dtype=bool)
        if self.actuated.shape != (4,) or not self.actuated.any():
            raise ValueError(f"actuated = {actuated!r}: four booleans, at least one True")
        limit = model.params.effort_limit if u_limit is None else u_limit
        self.u_limit = np.broadcast_to(np.asarray(limit, dtype=float), (4,)).copy()
        if np.any(~(self.u_limit > 0)):
            raise ValueError(f"u_limit = {u_limit!r}: must be > 0")

        self._x_hat = self.DeclareVectorInputPort("x_hat", 8)
        self._x_ref = self.DeclareVectorInputPort("x_ref", 8)
        self._a_ref = self.DeclareVectorInputPort("a_ref", 4)
        u0 = np.zeros(4) if u0 is None else np.asarray(u0, dtype=float)
        self._u = self.DeclareDiscreteState(u0)
        self._V = self.DeclareDiscreteState(1)
        self._stats = self.DeclareDiscreteState(len(self.COUNTERS))
        self.use_midpoint = bool(midpoint)
        self._a_prev = self.DeclareDiscreteState(4)  # a_ref at the previous update
        self.DeclareStateOutputPort("u", self._u)
        self.DeclareStateOutputPort("V", self._V)
        self.DeclarePeriodicDiscreteUpdateEvent(period_sec=self.Ts, offset_sec=0.0, update=self._update)

    # ---------------------------------------------------------------- the law
    def control(self, x_hat, x_ref, a_ref):  # pragma: no cover - interface
        """(u, V): the torque (4) before masking and clamping, and the Lyapunov function."""
        raise NotImplementedError

    def _update(self, context, discrete_state):
        x_hat = self._x_hat.Eval(context)
        x_ref = self._x_ref.Eval(context)
        a_ref = self._a_ref.Eval(context)
        u_prev = context.get_discrete_state(self._u).get_value()
        V_prev = context.get_discrete_state(self._V).get_value()[0]
        stats = context.get_discrete_state(self._stats).get_value().copy()
        stats[0] += 1
        x_law, x_ref_law, a_law = x_hat, x_ref, a_ref
        if self.use_midpoint and stats[0] > 1:
            a_prev = context.get_discrete_state(self._a_prev).get_value()
            with np.errstate(all="ignore"):
                x_law, x_ref_law, a_law = self.midpoint(x_hat, x_ref, a_ref, a_prev, u_prev)
        with np.errstate(all="ignore"):
            u, V = self.control(x_law, x_ref_law, a_law)
        u = np.where(self.actuated, np.asarray(u, dtype=float), 0.0)
        if not np.all(np.isfinite(u)):
            stats[1] += 1
            u = u_prev.copy() if np.all(np.isfinite(u_prev)) else np.zeros(4)
        clipped = np.clip(u, -self.u_limit, self.u_limit)
        if np.any(clipped != u):
            stats[2] += 1
        V = float(V) if np.isfinite(V) else (V_prev if np.isfinite(V_prev) else 0.0)
        discrete_state.get_mutable_vector(self._u).SetFromVector(clipped)
        discrete_state.get_mutable_vector(self._V).SetFromVector([V])
        discrete_state.get_mutable_vector(self._stats).SetFromVector(stats)
        discrete_state.get_mutable_vector(self._a_prev).SetFromVector(a_ref)

    def midpoint(self, x_hat, x_ref, a_ref, a_prev, u_prev):
        """(x, x_ref, a_ref) half a period ahead, at t_k + Ts/2: x + Ts/2 x'(x, u_prev) on the
        model, the reference by its Taylor expansion, a_ref + (a_ref - a_prev) / 2."""
        h = 0.5 * self.Ts
        q_d, v_d = split(x_ref)
        x_ref_mid = join(q_d + h * v_d + 0.5 * h * h * a_ref, v_d + h * a_ref)
        x_mid = x_hat + h * self.model.xdot(x_hat, u_prev)
        return x_mid, x_ref_mid, a_ref + 0.5 * (a_ref - a_prev)

    def counters(self, context) -> dict:
        """The run-time counters from this system's (sub)context."""
        values = context.get_discrete_state(self._stats).get_value()
        return {name: int(v) for name, v in zip(self.COUNTERS, values)}

    # ---------------------------------------------------------------- configuration
    def closed_loop_jacobian(self, x, h: float = 1e-6) -> np.ndarray:
        """d/dx of the continuous closed loop x' = f(x) + g(x) u(x, x_ref, 0) about the rest
        point x_ref = (q, 0) of ``x``, on the model, by central differences (paper order)."""
        x_ref = join(split(np.asarray(x, dtype=float))[0], np.zeros(4))

        def rhs(xi):
            u, _ = self.control(xi, x_ref, np.zeros(4))
            return self.model.xdot(xi, np.where(self.actuated, u, 0.0))

        J = np.empty((8, 8))
        for i in range(8):
            d = np.zeros(8)
            d[i] = h
            J[:, i] = (rhs(x_ref + d) - rhs(x_ref - d)) / (2 * h)
        return J

    def check_feasible(self, x, u=None, max_pole_ts: float = 0.5) -> float:
        """Raise ``ValueError`` if the fastest closed-loop pole p at rest at ``x`` gives
        |p| Ts > ``max_pole_ts`` (a loop sampled at Ts cannot follow it); returns |p| [rad/s].
        ``u`` is accepted for the H-inf controller's signature and ignored."""
        poles = np.linalg.eigvals(self.closed_loop_jacobian(x))
        fastest = float(np.abs(poles).max())
        if fastest * self.Ts > max_pole_ts:
            raise ValueError(
                f"the fastest closed-loop pole ({fastest:.4g} rad/s) times Ts = {self.Ts:g} s is "
                f"{fastest * self.Ts:.3g} > {max_pole_ts}: the sampled loop would be unstable; "
                "lower the gains or shorten Ts")
        return fastest


class ComputedTorqueController(HeldTorqueController):
    """Computed torque: u = M(q)(q_d'' - Kd e' - Kp e) + C(q, q') + G + d~(q').

    On the model-matched plant the joint errors obey e'' + Kd e' + Kp e = 0 (decoupled, per
    joint). Defaults: Kp = omega^2, Kd = 2 zeta omega with omega = 10 rad/s, zeta = 1, the
    per-joint bandwidth of the default H-inf weights. This is the flatness controller
    (eq. 114-115, corrected) with Kp = K1 K2, Kd = K1 + K2.

    V = 1/2 e'^T e' + 1/2 e^T Kp e (so V' = -e'^T Kd e' on the matched plant).

    With absent actuators (``actuated``), ``passive`` chooses what the law does:
        * ``"drop"`` (default): compute all four torques and drop the absent ones (what
          "computed torque cannot be applied as such" means in practice);
        * ``"collocated"``: collocated partial feedback linearization (Spong): the passive
          joints p get the acceleration their own rows of eq. (1) give with u_p = 0,
          a_p = -M_pp^-1 (M_pa a_a + h_p), and u_a = M_aa a_a + M_ap a_p + h_a; the actuated
          joints then obey e'' + Kd e' + Kp e = 0 exactly and the passive ones are left free.
    """

    def __init__(self, model, *, Kp=None, Kd=None, omega: float = 10.0, zeta: float = 1.0,
                 passive: str = "drop", **kwargs):
        kwargs.setdefault("name", "computed_torque_controller")
        super().__init__(model, **kwargs)
        if passive not in ("drop", "collocated"):
            raise ValueError(f"passive = {passive!r}: must be 'drop' or 'collocated'")
        self.passive = passive
        self.Kp = _diagonal_gain(omega**2 if Kp is None else Kp, "Kp")
        self.Kd = _diagonal_gain(2 * zeta * omega if Kd is None else Kd, "Kd")

    def control(self, x_hat, x_ref, a_ref):
        q, v = split(x_hat)
        q_d, v_d = split(x_ref)
        e, de = q - q_d, v - v_d
        a = np.asarray(a_ref) - self.Kd * de - self.Kp * e
        act = self.actuated
        if self.passive == "collocated" and not act.all():
            M = self.model.mass_matrix(q)
            h = self.model.bias(q, v)
            pas = ~act
            a = a.copy()
            a[pas] = -np.linalg.solve(M[np.ix_(pas, pas)], M[np.ix_(pas, act)] @ a[act] + h[pas])
            e, de = e[act], de[act]
            return M @ a + h, 0.5 * (de @ de + e @ (self.Kp[act] * e))
        u = self.model.inverse_dynamics(q, v, a)
        return u, 0.5 * (de @ de + e @ (self.Kp * e))


class LqrController(HeldTorqueController):
    """u = -K (x_hat - x_ref) + G, K fixed: Drake's ``LinearQuadraticRegulator(A, B, Q, R)``
    with A, B from ``ScaraModel.jacobians`` (eq. 16-17) at the nominal point ``x_nominal``
    (default: mid-range joints, at rest) and u = G there (the equilibrium torque);
    G = [0, 0, p4 g, 0] is added back as gravity compensation. No feedforward of the
    reference: a moving reference is followed with a lag.

    Default weights (cost integral of e^T Q e + u^T R u): Q = diag(100, 1) per joint as for
    the H-inf controller, R = (100 / omega^4) M^-T M^-1 at the nominal point, which gives
    every joint natural frequency ``omega`` (10 rad/s) at that point.
    V = e^T S e, the LQR cost-to-go (S from the same Riccati equation).
    """

    def __init__(self, model, *, Q=None, R=None, x_nominal=None, omega: float = 10.0, **kwargs):
        kwargs.setdefault("name", "lqr_controller")
        super().__init__(model, **kwargs)
        x_nom = mid_range_state(model) if x_nominal is None else np.asarray(x_nominal, dtype=float)
        q_nom, v_nom = split(x_nom)
        q_position = 100.0
        if Q is None:
            Q = np.tile([q_position, 1.0], 4)
        Q = np.diag(Q) if np.ndim(Q) == 1 else np.asarray(Q, dtype=float)
        if R is None:
            minv = model.mass_matrix_inverse(q_nom)
            R = q_position / omega**4 * (minv.T @ minv)
        R = np.diag(R) if np.ndim(R) == 1 else np.asarray(R, dtype=float)
        self.x_nominal = x_nom
        self.u_nominal = model.inverse_dynamics(q_nom, v_nom, np.zeros(4))
        self.A, self.B = model.jacobians(x_nom, self.u_nominal)
        self.Q, self.R = Q, 0.5 * (R + R.T)
        self.K, self.S = LinearQuadraticRegulator(self.A, self.B, self.Q, self.R)
        self.gravity = model.gravity(q_nom)

    def control(self, x_hat, x_ref, a_ref):
        e = np.asarray(x_hat) - np.asarray(x_ref)
        return -self.K @ e + self.gravity, float(e @ self.S @ e)


class PdGravityController(HeldTorqueController):
    """u = -Kp e - Kd e' + G(q): joint PD plus gravity compensation (no model otherwise).

    Defaults: Kp = omega^2 diag M(q_mid), Kd = 2 zeta omega diag M(q_mid) [N m/rad, N m s/rad;
    N/m, N s/m for the quill] with omega = 10 rad/s, zeta = 1. For a constant setpoint this
    is globally asymptotically stable for any positive Kp, Kd (Takegaki-Arimoto), with
    V = 1/2 e'^T M(q) e' + 1/2 e^T Kp e; a moving reference is followed with a lag.
    """

    def __init__(self, model, *, Kp=None, Kd=None, omega: float = 10.0, zeta: float = 1.0, **kwargs):
        kwargs.setdefault("name", "pd_controller")
        super().__init__(model, **kwargs)
        m_diag = np.diag(model.mass_matrix(split(mid_range_state(model))[0]))
        self.Kp = _diagonal_gain(omega**2 * m_diag if Kp is None else Kp, "Kp")
        self.Kd = _diagonal_gain(2 * zeta * omega * m_diag if Kd is None else Kd, "Kd")

    def control(self, x_hat, x_ref, a_ref):
        q, v = split(x_hat)
        q_d, v_d = split(x_ref)
        e, de = q - q_d, v - v_d
        u = -self.Kp * e - self.Kd * de + self.model.gravity(q)
        V = 0.5 * de @ self.model.mass_matrix(q) @ de + 0.5 * e @ (self.Kp * e)
        return u, float(V)
