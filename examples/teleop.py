"""Drive the SCARA from a browser: Meshcat sliders set the tool pose, a controller tracks it live.

The same as ``scara-drake meshcat`` (see :mod:`scara_drake.app.teleop`): open the printed URL,
move the sliders (tool x, y, z and yaw through the inverse kinematics, or ``--sliders
joint``), press ``run setpoint1`` .. ``run setpoint8`` (keys 1-8) to run a test, ``flip
elbow`` (E) to change the arm's branch, and stop with Ctrl-C or ``quit`` (Q).

Run: ``python examples/teleop.py [--controller hinf] [--sliders cartesian|joint] [--duration S]``
"""

from __future__ import annotations

import argparse
import sys

from scara_drake.app.meshcat_utils import session_url, start_meshcat
from scara_drake.app.teleop import SLIDER_MODES, run_teleop
from scara_drake.control import registry


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--controller", default="hinf", choices=registry.names())
    parser.add_argument("--sliders", default="cartesian", choices=SLIDER_MODES)
    parser.add_argument("--duration", type=float, default=None,
                        help="stop after this many simulated seconds (default: until Ctrl-C)")
    parser.add_argument("--realtime-rate", type=float, default=1.0, help="0 = as fast as possible (default 1)")
    args = parser.parse_args(argv)
    if args.duration is not None and not args.duration > 0:
        parser.error(f"--duration {args.duration}: must be > 0")

    meshcat = start_meshcat()  # localhost only
    print(f"Meshcat: {session_url(meshcat)}  (open it in a browser; Ctrl-C to stop)", flush=True)
    report = run_teleop(meshcat, duration=args.duration, controller=args.controller, sliders=args.sliders,
                        realtime_rate=args.realtime_rate)
    tool, target = (", ".join(f"{v:.3f}" for v in p) for p in (report.tool, report.target_tool))
    print(f"stopped ({report.stopped_by}) after {report.simulated_s:.2f} s simulated; "
          f"tool at ({tool}) m, target ({target}) m")
    return 0


if __name__ == "__main__":
    sys.exit(main())
