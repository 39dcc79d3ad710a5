"""Add a controller in one file and one registry line: a toy "joint PD with feedforward".

A controller is a :class:`~scara_drake.control.held_torque.HeldTorqueController` subclass
that implements ``control(x_hat, x_ref, a_ref, model) -> (u, V)``; the base class gives it the
ports (x_hat, x_ref, a_ref, and the filter's theta_hat, d_hat -> u, V), the zero-order hold,
clamping to the effort limits, the non-finite guard and named counters; with an estimator
that estimates the robot's parameters, ``model`` is the model at the estimate. One
``register`` call makes its name work everywhere
a registry name does: ``simulate``, scenarios, ``build_closed_loop``, ``reproduce`` and
``montecarlo`` in this process.

Run: ``python examples/toy_controller.py [--reference setpoint4] [--duration 3]``
"""

from __future__ import annotations

import argparse
import sys

import numpy as np

from scara_drake.base.state import split
from scara_drake.control import registry
from scara_drake.control.held_torque import HeldTorqueController, diagonal_gain
from scara_drake.sim.simulate import simulate


class ToyPd(HeldTorqueController):
    """u = M(q_d) q_d'' + C + G + d~ (along the reference) - Kp e - Kd e', per joint gains
    scaled by the diagonal of M at mid-range so that every joint has the bandwidth ``omega``."""

    def __init__(self, model, *, omega: float = 10.0, **kwargs):
        kwargs.setdefault("name", "toy_pd")
        super().__init__(model, **kwargs)
        m = np.diag(model.mass_matrix(model.params.q_mid))
        self.Kp = diagonal_gain(omega**2 * m, "Kp")
        self.Kd = diagonal_gain(2.0 * omega * m, "Kd")

    def control(self, x_hat, x_ref, a_ref, model=None):
        # model: the model at the filter's parameter estimate, when the filter makes one
        q, v = split(x_hat)
        q_d, v_d = split(x_ref)
        e, de = q - q_d, v - v_d
        u = (model or self.model).inverse_dynamics(q_d, v_d, a_ref) - self.Kp * e - self.Kd * de
        return u, 0.5 * float(de @ de + e @ (self.Kp * e))


# the one registry line (a package controller's line lives in scara_drake/control/registry.py)
registry.register(registry.ControllerEntry("toy-pd", ToyPd, "joint PD with the reference's feedforward (a toy)"),
                  replace=True)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--reference", default="setpoint4", help="setpoint1..setpoint8 or a CSV file")
    parser.add_argument("--duration", type=float, default=3.0, help="simulated seconds (default 3)")
    args = parser.parse_args(argv)
    if not args.duration > 0:
        parser.error(f"--duration {args.duration}: must be > 0")
    for name in ("toy-pd", "computed-torque"):
        m = simulate(args.reference, controller=name, duration_s=args.duration, figures=False).metrics()
        worst = max(m["rmse_second_half"][k] for k in ("x1", "x3", "x5", "x7"))
        print(f"{name:<16} worst 2nd-half position RMSE {worst:.3e} rad or m; "
              f"counters {m['counters']['controller_updates']} updates, "
              f"{m['counters']['controller_saturated_updates']} saturated")
    return 0


if __name__ == "__main__":
    sys.exit(main())
