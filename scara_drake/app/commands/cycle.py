"""``scara-drake cycle``: a pick-and-place cycle in task space, planned by Toppra and tracked."""

from scara_drake.app.commands.args import (
    add_controller_argument,
    add_scale_arguments,
    add_scenario_argument,
    cycles_int,
    nonnegative_float,
    positive_float,
    scenario_overrides,
)

HELP = "a task-space pick-and-place cycle: plan (IK + Toppra), track, report cycle time and error"
DESCRIPTION = ("Without --waypoints: the standard SCARA cycle (up 25 mm, across 305 mm, down 25 mm, a "
               "50 ms place dwell, and back). The path is time-parametrized by Drake's Toppra within --margin "
               "x the URDF's velocity and effort limits for the nominal model plus the payload, then tracked "
               "by the controller on a robot that carries --payload (unknown to the controller's model). "
               "Writes the usual results plus cycle.json and cycle.png.")


def add_arguments(p):
    p.add_argument("--out", required=True, help="output directory")
    p.add_argument("--waypoints", default=None, metavar="FILE.csv",
                   help="tool waypoints, header x,y,z,yaw (m, rad; optional columns move, dwell_s)")
    p.add_argument("--payload", type=nonnegative_float, default=None, help="payload on the tool [kg] (default 0)")
    add_scale_arguments(p)
    add_controller_argument(p)
    p.add_argument("--margin", type=positive_float, default=None,
                   help="fraction of the velocity and effort limits the plan may use (default 0.8)")
    add_scenario_argument(p, "a scenario to start from (default: the packaged 'cycle')")
    p.add_argument("--noise", type=nonnegative_float, default=None, help="position noise std [rad, m]")
    p.add_argument("--cycles", type=cycles_int, default=None, metavar="N",
                   help="drive the cycle N times in a row (default 1); cycle.json reports each")
    p.add_argument("--meshcat", action="store_true", help="watch in Meshcat (the path as a line) and write replay.html")


def run(args) -> int:
    from scara_drake.base.io import check_output_dir
    from scara_drake.sim.scenario import TaskReference, resolve_scenario
    from scara_drake.studies.cycle import run_cycle

    out = check_output_dir(args.out)
    scenario = resolve_scenario(args.scenario or "cycle")
    task = scenario.reference if isinstance(scenario.reference, TaskReference) else TaskReference()
    if args.waypoints is not None:
        task = task.replace(waypoints_file=args.waypoints)
    if args.margin is not None:
        task = task.replace(margin=args.margin)
    if args.cycles is not None:
        task = task.replace(cycles=args.cycles)
    scenario = scenario.replace(reference=task, **scenario_overrides(args, scenario)).validate()
    meshcat = None
    if args.meshcat:
        from scara_drake.app.meshcat_utils import replay_written, session_url, start_meshcat

        meshcat = start_meshcat()
        print(f"Meshcat: {session_url(meshcat)}", flush=True)
    m = run_cycle(scenario, out, meshcat=meshcat)
    fractions = ", ".join(f"{k} {v:.2f}" for k, v in m["peak_torque_fraction"].items())
    bound = f"{m['time_optimal_bound_s']:.3f} s (x{m['cycle_over_bound']:.2f})" if m["time_optimal_bound_s"] else "-"
    print(f"scara-drake cycle: {m['controller']}, payload {m['true_payload_kg']:g} kg: cycle {m['cycle_time_s']:.3f} s "
          f"at margin {m['margin']:g}, time-optimal bound {bound}; tool error max {m['max_tool_error_mm']:.4f} mm, "
          f"RMS {m['rms_tool_error_mm']:.4f} mm, at the place points {m['max_place_error_mm']:.4f} mm; "
          f"peak torque / limit: {fractions}" + ("; SATURATED" if m["saturated"] else ""))
    if m["cycles"] > 1:
        for row in m["per_cycle"]:
            print(f"  cycle {row['cycle']}: tool error max {row['max_tool_error_mm']:.4f} mm, RMS "
                  f"{row['rms_tool_error_mm']:.4f} mm, at the place points {row['max_place_error_mm']:.4f} mm")
    print(f"wrote {out / 'cycle.json'}, {out / 'cycle.png'} and the results in {out}")
    if meshcat is not None:
        replay_written(meshcat, out)
    return 0
