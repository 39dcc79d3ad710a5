"""``scara-drake tune``: the one bandwidth every controller is tuned to, and the H-inf weights."""

from scara_drake.app.commands.args import name_text

HELP = "the controllers' tuning: the H-inf weights and each controller's measured modes"
DESCRIPTION = ("Prints the H-infinity weights in use (Q, rho and how rho was chosen) and, for "
               "every registered controller, the natural frequency and damping per joint of "
               "its closed loop at mid-range, measured from the gain it applies. --fit redoes "
               "the fit (rho = margin x the smallest rho feasible along the eight references; "
               "a few minutes); --write stores it as the packaged tuning.")


def add_arguments(p):
    p.add_argument("--fit", action="store_true", help="fit the H-inf weights afresh instead of reading them")
    p.add_argument("--write", action="store_true", help="with --fit: store the result in scara_drake/data/"
                                                        "hinf_tuning.json (the packaged URDF only)")
    p.add_argument("--urdf", type=name_text, default=None, help="the robot (default: the packaged URDF)")


def run(args) -> int:
    from scara_drake.base.errors import ConfigError
    from scara_drake.control import registry, tuning
    from scara_drake.control.held_torque import mid_range_state
    from scara_drake.robot.model import ScaraModel
    from scara_drake.robot.parameters import ScaraParameters

    if args.write and not args.fit:
        raise ConfigError("--write stores a new fit: give --fit as well")
    if args.write and args.urdf is not None:
        raise ConfigError("--write stores the packaged robot's tuning: drop --urdf (another robot is fitted "
                          "when its controller is built)")
    model = ScaraModel(ScaraParameters.from_urdf(args.urdf))
    if args.fit:
        t = tuning.tune_hinf(model, log=lambda line: print(f"fit: {line}", flush=True))
        if args.write:
            print(f"wrote {tuning.write_stored(t)}")
    else:
        t = tuning.hinf_tuning(model, args.urdf)
    print(f"bandwidth at mid-range: wn = {tuning.WN:g} rad/s, zeta = {tuning.ZETA:g} per joint unless a controller "
          "states its own (hinf: 30 rad/s)")
    print(f"H-inf weights ({t.source}):")
    print("  Q = diag(" + ", ".join(f"{v:.5g}" for v in t.Q) + ")")
    print(f"  rho = {t.rho:.5g} = {t.margin:g} x {t.rho_envelope:.5g} (the smallest rho feasible along the "
          f"references; at rest at mid-range {t.rho_min_mid:.5g})")
    print("  LQR Q = diag(" + ", ".join(f"{v:.5g}" for v in t.lqr_Q) + ")")
    x = mid_range_state(model)
    print(f"{'controller':<18}" + "".join(f"{'joint ' + str(j) + ' wn, zeta':>22}" for j in range(1, 5)))
    for name in registry.names():
        controller = registry.create(name, model, 1e-3, {"urdf": args.urdf} if name.startswith("hinf") else None)
        modes = tuning.joint_modes(controller.closed_loop_jacobian(x))
        print(f"{name:<18}" + "".join(f"{wn:>14.3f}, {zeta:>5.3f} " for wn, zeta, _ in modes))
    return 0
