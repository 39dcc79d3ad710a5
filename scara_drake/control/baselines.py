"""The controllers the paper argues against (section 7, points (iii) and (v)), on the one
controller base :class:`~scara_drake.control.held_torque.HeldTorqueController`.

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

from scara_drake.base.errors import ConfigError
from scara_drake.base.state import split
from scara_drake.control.held_torque import HeldTorqueController, diagonal_gain, gain_matrix, mid_range_state
from scara_drake.control.tuning import WN, ZETA, acceleration_weight, computed_torque_gains, hinf_tuning, pd_gains
from scara_drake.kernels.laws import COMPUTED_TORQUE


class ComputedTorqueController(HeldTorqueController):
    """Computed torque: u = M(q)(q_d'' - Kd e' - Kp e) + C(q, q') + G + d~(q').

    On the model-matched plant the joint errors obey e'' + Kd e' + Kp e = 0 (decoupled, per
    joint). Defaults: Kp = omega^2, Kd = 2 zeta omega with (omega, zeta) the project's one
    bandwidth (:mod:`scara_drake.control.tuning`: 10 rad/s, 1). This is the flatness controller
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

    def __init__(self, model, *, Kp=None, Kd=None, omega: float = WN, zeta: float = ZETA,
                 passive: str = "drop", **kwargs):
        kwargs.setdefault("name", "computed_torque_controller")
        super().__init__(model, **kwargs)
        if passive not in ("drop", "collocated"):
            raise ConfigError(f"passive = {passive!r}: must be 'drop' or 'collocated'")
        self.passive = passive
        kp, kd = computed_torque_gains(omega, zeta)
        self.Kp = diagonal_gain(kp if Kp is None else Kp, "Kp")
        self.Kd = diagonal_gain(kd if Kd is None else Kd, "Kd")
        self._collocated = self.passive == "collocated" and not self.actuated.all()
        self._use_acceleration_law(COMPUTED_TORQUE, self.Kp, self.Kd)
        if self._collocated:
            self._use_kernel(None)  # the collocated law is the Python one below

    def control(self, x_hat, x_ref, a_ref, model=None):
        if not self._collocated:
            return self.acceleration_law(x_hat, x_ref, a_ref, model)
        m = model or self.model
        q, v = split(x_hat)
        q_d, v_d = split(x_ref)
        e, de = q - q_d, v - v_d
        a = np.asarray(a_ref) - self.Kd * de - self.Kp * e
        act = self.actuated
        M = m.mass_matrix(q)
        h = m.bias(q, v)
        pas = ~act
        a[pas] = -np.linalg.solve(M[np.ix_(pas, pas)], M[np.ix_(pas, act)] @ a[act] + h[pas])
        e, de = e[act], de[act]
        return M @ a + h, 0.5 * (de @ de + e @ (self.Kp[act] * e))


class LqrController(HeldTorqueController):
    """u = -K (x_hat - x_ref) + G, K fixed: Drake's ``LinearQuadraticRegulator(A, B, Q, R)``
    with A, B from ``ScaraModel.jacobians`` (eq. 16-17) at the nominal point ``x_nominal``
    (default: mid-range joints, at rest) and u = G there (the equilibrium torque);
    G = [0, 0, p4 g, 0] is added back as gravity compensation. No feedforward of the
    reference: a moving reference is followed with a lag.

    Default weights (cost integral of e^T Q e + u^T R u): R = M^-T M^-1 at the nominal point
    (every joint the same normalized double integrator) and Q = diag(q_p, q_v) per joint
    fitted so that A - B K there has the project's one bandwidth per joint
    (:mod:`scara_drake.control.tuning`: 10 rad/s, zeta 1, friction and coupling included).
    V = e^T S e, the LQR cost-to-go (S from the same Riccati equation).
    """

    def __init__(self, model, *, Q=None, R=None, x_nominal=None, urdf=None, **kwargs):
        kwargs.setdefault("name", "lqr_controller")
        super().__init__(model, **kwargs)
        x_nom = mid_range_state(model) if x_nominal is None else np.asarray(x_nominal, dtype=float)
        q_nom, v_nom = split(x_nom)
        if Q is None:
            Q = np.asarray(hinf_tuning(model, urdf).lqr_Q, dtype=float)
        Q = np.diag(Q) if np.ndim(Q) == 1 else np.asarray(Q, dtype=float)
        if R is None:
            R = acceleration_weight(model, q_nom)
        R = np.diag(R) if np.ndim(R) == 1 else np.asarray(R, dtype=float)
        self.x_nominal = x_nom
        self.u_nominal = model.inverse_dynamics(q_nom, v_nom, np.zeros(4))
        self.A, self.B = model.jacobians(x_nom, self.u_nominal)
        self.Q, self.R = Q, 0.5 * (R + R.T)
        self.K, self.S = LinearQuadraticRegulator(self.A, self.B, self.Q, self.R)
        self.gravity = model.gravity(q_nom)

    def control(self, x_hat, x_ref, a_ref, model=None):
        e = np.asarray(x_hat) - np.asarray(x_ref)
        gravity = self.gravity if model is None else model.gravity(self.x_nominal[0::2])
        return -self.K @ e + gravity, float(e @ self.S @ e)


class PdGravityController(HeldTorqueController):
    """u = -Kp e - Kd e' + G(q): PD plus gravity compensation with constant gains (no model
    otherwise).

    Kp, Kd: scalars, 4 values (decentralized) or symmetric positive definite 4 x 4 matrices.
    Defaults: Kp = omega^2 M(q_mid), Kd = 2 zeta omega M(q_mid) - diag(b) and the project's one
    bandwidth (:func:`scara_drake.control.tuning.pd_gains`: omega = 10 rad/s, zeta = 1), so at
    mid-range the loop is e'' + 2 zeta omega e' + omega^2 e = 0 per joint; elsewhere M(q)
    differs from M(q_mid) and so does the bandwidth.
    For a constant setpoint this is globally asymptotically stable for any positive definite
    Kp, Kd (Takegaki-Arimoto), with V = 1/2 e'^T M(q) e' + 1/2 e^T Kp e; a moving reference is
    followed with a lag.
    """

    def __init__(self, model, *, Kp=None, Kd=None, omega: float = WN, zeta: float = ZETA, **kwargs):
        kwargs.setdefault("name", "pd_controller")
        super().__init__(model, **kwargs)
        kp, kd = pd_gains(model, omega, zeta)
        self.Kp = gain_matrix(kp if Kp is None else Kp, "Kp")
        self.Kd = gain_matrix(kd if Kd is None else Kd, "Kd")

    def control(self, x_hat, x_ref, a_ref, model=None):
        m = model or self.model
        q, v = split(x_hat)
        q_d, v_d = split(x_ref)
        e, de = q - q_d, v - v_d
        u = -self.Kp @ e - self.Kd @ de + m.gravity(q)
        V = 0.5 * de @ m.mass_matrix(q) @ de + 0.5 * e @ self.Kp @ e
        return u, float(V)
