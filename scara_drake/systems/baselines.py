"""The controllers the paper argues against (section 7, points (iii) and (v)), on the one
controller base :class:`~scara_drake.systems.held_torque.HeldTorqueController`.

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

from scara_drake.errors import ConfigError
from scara_drake.state import split
from scara_drake.systems.held_torque import HeldTorqueController, diagonal_gain, mid_range_state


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
            raise ConfigError(f"passive = {passive!r}: must be 'drop' or 'collocated'")
        self.passive = passive
        self.Kp = diagonal_gain(omega**2 if Kp is None else Kp, "Kp")
        self.Kd = diagonal_gain(2 * zeta * omega if Kd is None else Kd, "Kd")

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
        self.Kp = diagonal_gain(omega**2 * m_diag if Kp is None else Kp, "Kp")
        self.Kd = diagonal_gain(2 * zeta * omega * m_diag if Kd is None else Kd, "Kd")

    def control(self, x_hat, x_ref, a_ref):
        q, v = split(x_hat)
        q_d, v_d = split(x_ref)
        e, de = q - q_d, v - v_d
        u = -self.Kp * e - self.Kd * de + self.model.gravity(q)
        V = 0.5 * de @ self.model.mass_matrix(q) @ de + 0.5 * e @ (self.Kp * e)
        return u, float(V)
