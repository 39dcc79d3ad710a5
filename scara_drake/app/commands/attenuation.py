"""``scara-drake attenuation``: the H-infinity claim of section 4.3 as a check that can fail."""

from scara_drake.app.commands.args import add_scenario_argument, name_text

HELP = ("the H-infinity norm of the linearized loop (with the filter) along the "
        "references against rho, and an injected-sine run")
DESCRIPTION = ("At frozen operating points along each reference: the closed loop's H-infinity "
               "norm from w to z = [Q^1/2 e; R^1/2 u], with the true state and through the "
               "filter, for the design channel (w through L) and the torque channel; holds when "
               "the design channel's norm through the filter stays below rho at every point. "
               "Then a run from zero initial error with a sine at the torque channel's peak. "
               "Writes attenuation.json.")


def add_arguments(p):
    p.add_argument("--out", required=True)
    add_scenario_argument(p, "the scenario whose filter and robot are used (default: the default Scenario)")
    p.add_argument("--controller", type=name_text, default="hinf", help="an H-infinity controller (default hinf)")
    p.add_argument("--references", type=name_text, default=None,
                   help="comma-separated references (default: setpoint1..setpoint8)")
    p.add_argument("--points", type=int, default=12, help="frozen points per reference, 2..200 (default 12)")
    p.add_argument("--no-sine", action="store_true", help="skip the injected-sine run")


def run(args) -> int:
    from pathlib import Path

    from scara_drake.base.errors import ConfigError
    from scara_drake.base.io import atomic_write_json, check_output_dir, ensure_writable_dir
    from scara_drake.control import registry
    from scara_drake.sim.scenario import Scenario, resolve_scenario
    from scara_drake.studies.hinf_norms import check

    if not 2 <= args.points <= 200:
        raise ConfigError(f"--points {args.points}: must be within 2..200")
    registry.get(args.controller)
    check_output_dir(args.out)
    scenario = resolve_scenario(args.scenario) if args.scenario else Scenario()
    refs = [r.strip() for r in args.references.split(",") if r.strip()] if args.references else None
    result = check(scenario, args.controller, refs, points=args.points, sine=not args.no_sine)
    out = ensure_writable_dir(args.out)
    atomic_write_json(Path(out) / "attenuation.json", result)
    verdict = "holds" if result["holds"] else "FAILS"
    print(f"scara-drake attenuation: {args.controller}, rho = {result['rho']:.4g}; design channel (w through L = I): "
          f"||T||_inf {result['hinf_norm_design_channel_state_feedback']:.4g} with the true state, "
          f"{result['hinf_norm_design_channel']:.4g} through the filter: {verdict} "
          f"({len(result['points'])} points, {len(result['failed_points'])} without a solution)")
    print(f"  torque channel (w a generalized force [N m, N]): ||T||_inf "
          f"{result['hinf_norm_torque_channel_state_feedback']:.4g} with the true state, "
          f"{result['hinf_norm_torque_channel']:.4g} through the filter (no bound is claimed for it)")
    if "injected_sine" in result:
        s = result["injected_sine"]
        print(f"  injected sine: {s['amplitude']:g} at {s['frequency_rad_s']:.3g} rad/s on joint {s['joint']} "
              f"from zero error: gamma^2 = {s['gamma2']:.4g} against the linear "
              f"{s['linear_norm2_torque_channel_mid_range']:.4g}")
    print(f"wrote {Path(out) / 'attenuation.json'}")
    return 0 if result["holds"] else 1
