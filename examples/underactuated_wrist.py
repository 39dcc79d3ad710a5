"""The paper's claim (i): the H-infinity method "is also applicable when the number of
control inputs is not equal to the robot's number of DOFs" (section 7.1, point (v)).

The wrist motor is removed: B keeps three columns and the wrist (theta4) moves only
through its inertial coupling -p5 with the arm and its friction b4. Row 4 of eq. (1) with
u4 = 0 reads p5 (theta4'' - theta1'' - theta2'') + b4 theta4' = 0 (no Coriolis or gravity
term), which integrates to the constant of motion

    xi = p5 (x8 - x2 - x4) + b4 x7.

So the wrist angle x7 is not reachable: between two states of rest it cannot change,
whatever the arm does (it moves by at most p5/b4 = 0.125 s times the relative speed while
the arm moves). In the linearization x7 is an uncontrollable mode at 0, so it must be
left out of the H-inf controller's tracked states, else eq. (82) has no stabilizing
solution. The wrist velocity x8 is reachable only through the arm's accelerations, so
tracking it costs arm tracking.

Variants compared (all with the H-inf KF in the loop):

* ``hinf-4``: the H-inf controller with all four motors (reference);
* ``hinf-3-no-x7``: wrist motor removed, tracked = all states but x7;
* ``hinf-3-arm``: wrist motor removed, tracked = x1..x6 (the wrist left to itself);
* ``ct-4``: computed torque with all four motors;
* ``ct-3-dropped``: computed torque, its wrist torque simply dropped (set to 0);
* ``ct-3-collocated``: computed torque for the three actuated joints with the passive
  wrist's acceleration taken from its own row, theta4'' = theta1'' + theta2'' - (b4/p5)
  theta4' (collocated partial feedback linearization, ``passive="collocated"``), so the
  arm's torques match what the passive wrist really does.

Run: ``python examples/underactuated_wrist.py [--reference setpoint4] [--duration 4]``.
"""

from __future__ import annotations

import argparse
import sys

import numpy as np

from scara_drake.base.state import STATE_NAMES
from scara_drake.sim.simulate import simulate
from scara_drake.studies.claims import TRACKED_WITHOUT_X7 as ALL_BUT_X7  # the fewer-inputs claim's runs
from scara_drake.studies.claims import WRIST_MOTOR_REMOVED

ARM_ONLY = (True,) * 6 + (False, False)


def conserved_quantity(model, x):
    """xi = p5 (x8 - x2 - x4) + b4 x7 along a trajectory x (N, 8): constant when u4 = 0."""
    x = np.asarray(x)
    p5, b4 = model.params.p[4], model.params.b[3]
    return p5 * (x[:, 7] - x[:, 1] - x[:, 3]) + b4 * x[:, 6]


def variants():
    """name -> keyword arguments of :func:`scara_drake.sim.simulate.simulate`."""
    return {
        "hinf-4": dict(controller="hinf"),
        "hinf-3-no-x7": dict(controller="hinf", controller_options={"actuated": WRIST_MOTOR_REMOVED,
                                                                     "tracked": ALL_BUT_X7}),
        "hinf-3-arm": dict(controller="hinf", controller_options={"actuated": WRIST_MOTOR_REMOVED,
                                                                   "tracked": ARM_ONLY}),
        "ct-4": dict(controller="computed-torque"),
        "ct-3-dropped": dict(controller="computed-torque", controller_options={"actuated": WRIST_MOTOR_REMOVED}),
        "ct-3-collocated": dict(controller="computed-torque",
                                controller_options={"actuated": WRIST_MOTOR_REMOVED, "passive": "collocated"}),
    }


def run_variant(name: str, reference: str = "setpoint4", duration: float = 4.0, noise_std: float = 1e-5,
                seed: int = 0):
    """One closed-loop run of variant ``name``; returns the SimulationResult."""
    return simulate(reference, duration_s=duration, noise_std=noise_std, seed=seed, figures=False,
                    **variants()[name])


def summarize(result, model=None) -> dict:
    """2nd-half RMSE per state, the wrist's final error, max |u4| and the drift of xi."""
    m = result.metrics()
    out = {"rmse_second_half": m["rmse_second_half"], "max_abs_u": m["max_abs_u"]}
    out["x7_final_error"] = float(result.x[-1, 6] - result.x_ref[-1, 6])
    if model is not None:
        xi = conserved_quantity(model, result.x)
        out["xi_drift"] = float(np.abs(xi - xi[0]).max())
    return out


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--reference", default="setpoint4", help="setpoint1..setpoint8 (default setpoint4)")
    parser.add_argument("--duration", type=float, default=4.0, help="seconds (default 4)")
    parser.add_argument("--noise", type=float, default=1e-5, help="position noise std (default 1e-5)")
    parser.add_argument("--variants", default=",".join(variants()),
                        help=f"comma-separated subset of {','.join(variants())}")
    args = parser.parse_args(argv)
    from scara_drake import ScaraModel

    model = ScaraModel()
    names = [n.strip() for n in args.variants.split(",") if n.strip()]
    unknown = set(names) - set(variants())
    if unknown:
        parser.error(f"unknown variants {sorted(unknown)}")
    print(f"{args.reference}, {args.duration:g} s, noise {args.noise:g}: 2nd-half RMSE per state")
    print(f"{'variant':<16}" + "".join(f"{s:>10}" for s in STATE_NAMES) + f"{'max|u4|':>10}{'xi drift':>10}")
    for name in names:
        s = summarize(run_variant(name, args.reference, args.duration, args.noise), model)
        r = s["rmse_second_half"]
        print(f"{name:<16}" + "".join(f"{r[k]:10.2e}" for k in STATE_NAMES)
              + f"{s['max_abs_u']['u4']:10.2e}{s['xi_drift']:10.2e}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
