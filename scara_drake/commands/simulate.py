"""``scara-drake simulate``: one closed-loop run."""

import sys

from scara_drake.commands.args import nonnegative_float, positive_float


def add_parser(sub):
    from scara_drake.closed_loop import CONTROLLERS

    p = sub.add_parser("simulate", help="run one closed-loop simulation and write its results")
    p.add_argument("--controller", default="hinf", choices=CONTROLLERS)
    p.add_argument("--reference", default="setpoint1",
                   help="setpoint1..setpoint8, or a CSV file with header t,q1,q2,q3,q4")
    p.add_argument("--duration", type=positive_float, default=None,
                   help="seconds (default: the reference's duration, 10 s for the setpoints)")
    p.add_argument("--out", required=True, help="output directory")
    p.add_argument("--seed", type=int, default=0, help="measurement noise seed")
    p.add_argument("--noise", type=nonnegative_float, default=1e-5,
                   help="position measurement noise std [rad, m] (default 1e-5)")
    p.add_argument("--m2-change", type=float, default=0.0,
                   help="real m2 = (1 + FRACTION) x nominal, the model stays nominal (0.6 = +60 %%)")
    p.add_argument("--ts", type=positive_float, default=1e-3, help="sampling period [s] (default 1e-3)")
    p.add_argument("--law", default="feedforward", choices=("feedforward", "paper"),
                   help="H-inf control law: u = u_ref - K e (default) or the printed u = -K e")
    p.add_argument("--meshcat", action="store_true",
                   help="visualize in Meshcat and write a self-contained replay.html")
    p.add_argument("--meshcat-host", default="localhost",
                   help="interface Meshcat listens on (default localhost; others warn)")
    p.add_argument("--fault", action="append", default=[], metavar="SPEC",
                   help="inject a fault, e.g. sensor-nan:joint=2:t=3.0, dropout:t=2..2.5, "
                        "torque-limit:joint=1:value=5 (repeatable; see scara_drake/faults.py)")
    p.add_argument("--urdf", default=None, help="robot URDF (default: the packaged one)")
    p.add_argument("--rho", type=float, default=None, help="H-inf attenuation level rho (default 20)")
    p.add_argument("--r", type=float, default=None,
                   help="H-inf scalar input weight r (R = r I, the paper's form; default: the per-joint R)")
    p.add_argument("--kf-theta", type=float, default=None, help="H-inf Kalman filter theta (default 0.01)")
    p.set_defaults(func=run)


def print_metrics(metrics: dict) -> None:
    names = list(metrics["rmse"])
    print(f"{'':<24}" + "".join(f"{n:>11}" for n in names))
    for key, label in (("rmse", "tracking RMSE"), ("rmse_second_half", "RMSE, 2nd half"),
                       ("estimation_rmse", "estimation RMSE"), ("convergence_time_s", "convergence [s]")):
        print(f"{label:<24}" + "".join(f"{metrics[key][n]:>11.3e}" for n in names))
    inputs = list(metrics["energy_share_percent"])
    print(f"{'':<24}" + "".join(f"{n:>11}" for n in inputs))
    print(f"{'energy share [%]':<24}" + "".join(f"{metrics['energy_share_percent'][n]:>11.2f}" for n in inputs))
    print(f"{'max |u|':<24}" + "".join(f"{metrics['max_abs_u'][n]:>11.3f}" for n in inputs))
    events = {k: v for k, v in metrics["counters"].items() if not k.endswith("updates") or "saturated" in k}
    print("events: " + ", ".join(f"{k} = {v}" for k, v in events.items()))


def run(args) -> int:
    from scara_drake.io import ensure_writable_dir
    from scara_drake.simulate import simulate

    out = ensure_writable_dir(args.out)
    meshcat = None
    if args.meshcat:
        from scara_drake.meshcat_utils import start_meshcat

        meshcat = start_meshcat(host=args.meshcat_host)
        print(f"Meshcat: {meshcat.web_url()}")

    def progress(t, total):
        print(f"\r  simulated {t:6.2f} / {total:.2f} s", end="", file=sys.stderr, flush=True)

    options = None
    if args.controller == "hinf":
        options = {"law": args.law}
        if args.rho is not None:
            options["rho"] = args.rho
        if args.r is not None:
            if not args.r > 0:
                raise ValueError(f"r = {args.r}: the input weight must be > 0")
            options["R"] = args.r
    elif args.rho is not None or args.r is not None:
        raise ValueError(f"--rho and --r are H-inf weights; controller {args.controller!r} has none")
    kf_options = None if args.kf_theta is None else {"theta": args.kf_theta}
    result = simulate(controller=args.controller, reference=args.reference, duration=args.duration,
                      seed=args.seed, noise_std=args.noise, m2_change=args.m2_change, Ts=args.ts,
                      controller_options=options, kf_options=kf_options, urdf=args.urdf, faults=args.fault,
                      meshcat=meshcat, out=out, progress=progress if sys.stderr.isatty() else None)
    if sys.stderr.isatty():
        print(file=sys.stderr)
    metrics = result.metrics()
    duration = result.config["duration"]
    print(f"scara-drake simulate: {args.controller} on {result.config['reference']}, {duration:g} s "
          f"simulated in {result.wall_time_s:.2f} s wall ({metrics['realtime_factor']:.2f}x real time)")
    print_metrics(metrics)
    print(f"wrote {out / 'result.npz'}, {out / 'metrics.json'} and figures in {out}")
    if meshcat is not None:
        print(f"wrote {out / 'replay.html'} (opens offline in any browser)")
        if sys.stdin.isatty():
            input(f"Meshcat is live at {meshcat.web_url()}; press Enter to quit ")
    return 0
