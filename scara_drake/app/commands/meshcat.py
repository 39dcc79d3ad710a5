"""``scara-drake meshcat``: drive the robot live from Meshcat sliders (see :mod:`scara_drake.app.teleop`)."""

import argparse

from scara_drake.app.commands.args import add_controller_argument, duration_float, noise_float, number, ts_float
from scara_drake.base.errors import ConfigError


def port_number(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
    if not 1 <= value <= 65535:
        raise argparse.ArgumentTypeError(f"{value} must be a TCP port, 1..65535")
    return value


HELP = "live Meshcat: sliders set the target, the controller tracks it in real time"
DESCRIPTION = ("Open a live Meshcat page (bound to localhost): sliders set the tool point x, y, z and "
               "yaw (or the four joints), the chosen controller tracks them in real time, a trail shows "
               "the tool path, and buttons run the eight setpoint tests. Ctrl-C (or the page's quit "
               "button) ends it.")


def add_arguments(p):
    add_controller_argument(p, default="hinf", help=None)
    p.add_argument("--sliders", default="cartesian",
                   help="cartesian: tool x, y, z, yaw through inverse kinematics (default); joint: theta1..4")
    p.add_argument("--elbow", default="up",
                   help="inverse kinematics branch: up = theta2 >= 0 (default), down = theta2 <= 0")
    p.add_argument("--duration", type=duration_float, default=None,
                   help="stop after this many simulated seconds (default: run until Ctrl-C)")
    p.add_argument("--realtime-rate", type=number(0.0, 1000.0), default=1.0,
                   help="target simulated seconds per wall second (default 1; 0 = as fast as possible)")
    p.add_argument("--omega", type=number(0.0, 1000.0, open_lo=True), default=4.0,
                   help="slider smoothing bandwidth [rad/s]: a step settles in 6.6/omega s (default 4)")
    p.add_argument("--ts", type=ts_float, default=1e-3, help="sampling period [s] (default 1e-3)")
    p.add_argument("--noise", type=noise_float, default=1e-5,
                   help="position measurement noise std [rad, m] (default 1e-5)")
    p.add_argument("--test-duration", type=duration_float, default=None,
                   help="seconds each setpoint test button runs (default: the test's own, 10 s)")
    p.add_argument("--host", default="localhost", help="interface Meshcat listens on (default localhost)")
    p.add_argument("--port", type=port_number, default=None, help="Meshcat port (default: the first free from 7000)")


def run(args) -> int:
    from scara_drake.app.meshcat_utils import session_url, start_meshcat
    from scara_drake.app.teleop import SLIDER_MODES, run_teleop
    from scara_drake.robot.kinematics import ELBOWS

    # checked before a server starts (the library checks them too, naming the same choices)
    if args.sliders not in SLIDER_MODES:
        raise ConfigError(f"--sliders {args.sliders!r}: choose one of {', '.join(SLIDER_MODES)}")
    if args.elbow not in ELBOWS:
        raise ConfigError(f"--elbow {args.elbow!r}: choose one of {', '.join(ELBOWS)}")

    try:
        meshcat = start_meshcat(host=args.host, port=args.port)
    except RuntimeError as err:  # Drake: "Meshcat failed to open a websocket port."
        where = f"{args.host}:{args.port}" if args.port else f"{args.host}, ports 7000-7099"
        raise ConfigError(f"--host {args.host} --port {args.port}: Meshcat could not listen on {where} "
                         f"(in use, or not an address of this machine): {err}") from None
    print(f"Meshcat: {session_url(meshcat)}  (open it in a browser)", flush=True)
    print(f"{args.controller} controller; move the sliders ({args.sliders}), press 'run setpointN' (keys 1-8) "
          "to run a test, 'flip elbow' (E), and Ctrl-C or 'quit' (Q) to stop", flush=True)
    report = run_teleop(meshcat, duration=args.duration, controller=args.controller, sliders=args.sliders,
                        elbow=args.elbow, realtime_rate=args.realtime_rate, omega=args.omega, Ts=args.ts,
                        noise_std=args.noise, test_duration=args.test_duration,
                        log=lambda text: print(text, flush=True))
    rate = report.realtime_factor
    print(f"stopped ({report.stopped_by}) after {report.simulated_s:.2f} s simulated in {report.wall_s:.2f} s wall "
          f"({rate:.2f}x real time)" if rate else f"stopped ({report.stopped_by})")
    if args.realtime_rate > 0 and rate is not None and report.simulated_s > 1.0 and rate < 0.9 * args.realtime_rate:
        print(f"note: the {args.controller} loop runs slower than real time on this machine; "
              "a longer --ts or another --controller is faster")
    if report.tests:
        print("tests run: " + ", ".join(report.tests))
    err = 1e3 * float(((report.tool - report.target_tool) ** 2).sum() ** 0.5)
    print(f"tool point ({', '.join(f'{v:.4f}' for v in report.tool)}) m, {err:.2f} mm from the target")
    return 0
