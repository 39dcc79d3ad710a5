"""Flatness-based control in successive loops (paper section 6, eq. 107-122) as a Drake
LeafSystem, with the corrections of docs/ERRATA.md E30-E37."""

from __future__ import annotations

import numpy as np

from scara_drake.base.state import POSITION_INDICES, VELOCITY_INDICES
from scara_drake.control.held_torque import HeldTorqueController, diagonal_gain
from scara_drake.control.tuning import flatness_gains
from scara_drake.kernels.laws import FLATNESS

#: z = x[Z_FROM_X] (eq. 107): z1..z4 = x1, x3, x5, x7 (positions), z5..z8 = x2, x4, x6, x8.
Z_FROM_X = np.concatenate([POSITION_INDICES, VELOCITY_INDICES])


def z_from_x(x) -> np.ndarray:
    """The reordered state z of eq. (107) from the paper's x of eq. (11)."""
    return np.asarray(x)[..., Z_FROM_X]


class FlatnessController(HeldTorqueController):
    """Two cascaded loops on the flat outputs y = z_{1,4} = (theta1, theta2, theta3, theta4).

    Subsystem 1, z_{1,4}' = f_{1,4} + g_{1,4} z_{5,8} with f_{1,4} = 0, g_{1,4} = I (eq. 108,
    110), driven by the virtual input (eq. 114, with the derivative the print drops, E31)

        v1 = z_{5,8}^d = z_{1,4}^d' - K1 (z_{1,4} - z_{1,4}^d).

    Subsystem 2, z_{5,8}' = f_{5,8} + g_{5,8} u (eq. 109, 111) with g_{5,8} = M^-1 (rows 2,
    4, 6, 8 of g, E30) and f_{5,8} = -M^-1 (C + G + d~), driven by the real input (eq. 115,
    again with the derivative, E32)

        u = g_{5,8}^-1 [z_{5,8}^d' - f_{5,8} - K2 (z_{5,8} - z_{5,8}^d)]
          = M (z_{5,8}^d' - K2 e_{5,8}) + C + G + d~      (inverse dynamics),

    where z_{5,8}^d' = d/dt v1 = q_d'' - K1 (z_{5,8} - q_d') is computed analytically from
    the reference acceleration ``a_ref`` and the velocity error; nothing is differentiated
    numerically. With e_{1,4} = z_{1,4} - z_{1,4}^d and e_{5,8} = z_{5,8} - z_{5,8}^d the
    model-matched closed loop is the cascade (eq. 116-119 with the coupling term the
    print drops, E36)

        e_{5,8}' = -K2 e_{5,8},    e_{1,4}' = -K1 e_{1,4} + e_{5,8}

    so e_{1,4}' + K1 e_{1,4} = 0 once the inner loop has converged. The torque equals the
    computed-torque law with Kp = K1 K2, Kd = K1 + K2 (see ComputedTorqueController).
    Output ``V`` is eq. (120), V = 1/2 (e_{1,4}^T e_{1,4} + e_{5,8}^T e_{5,8}); along the
    cascade V' = -e_{1,4}^T K1 e_{1,4} + e_{1,4}^T e_{5,8} - e_{5,8}^T K2 e_{5,8} < 0 for
    (e_{1,4}, e_{5,8}) != 0 iff 4 k1_ii k2_ii > 1 (E36, E37), which the defaults satisfy.

    Defaults: (s + K1)(s + K2) = s^2 + 2 zeta wn s + wn^2 with the project's one bandwidth
    (:func:`scara_drake.control.tuning.flatness_gains`: wn = 10 rad/s, zeta = 1, so K1 = K2 = 10 rad/s,
    Kp = 100, Kd = 20, the computed-torque gains); 4 K1 K2 = 400 > 1 (E37).
    Ports, zero-order hold, clamping and counters: :class:`HeldTorqueController`; from the
    second update on, the law is evaluated at the middle of the hold interval (``midpoint``).
    """

    def __init__(self, model, *, K1=None, K2=None, **kwargs):
        kwargs.setdefault("name", "flatness_controller")
        super().__init__(model, **kwargs)
        k1, k2 = flatness_gains()
        self.K1 = diagonal_gain(k1 if K1 is None else K1, "K1")
        self.K2 = diagonal_gain(k2 if K2 is None else K2, "K2")
        self._use_acceleration_law(FLATNESS, self.K1, self.K2)

    def control(self, x_hat, x_ref, a_ref, model=None):
        """(u, V) of eq. (114)-(115) and (120), corrected, on ``model``
        (:func:`scara_drake.kernels.laws.acceleration_law`; tests/test_errata_flatness.py builds the
        same law step by step, subsystem by subsystem, and each printed step beside it)."""
        return self.acceleration_law(x_hat, x_ref, a_ref, model)
