"""Run one setpoint test with Meshcat: watch it live, and save a replay that opens offline.

Starts a Meshcat server bound to localhost (open the printed URL while it runs), records
the run, and writes ``OUT/replay.html``: Meshcat's self-contained page (scene, animation
and viewer inlined: ~2.3 MB, nearly all of it the viewer), which any browser opens from
disk, without a server or network. Also writes result.npz and metrics.json.

Run: ``python examples/meshcat_replay.py [--reference setpoint3] [--controller hinf] [--duration 3] [--out out/replay]``
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from scara_drake.app.meshcat_utils import session_url, start_meshcat
from scara_drake.control import registry
from scara_drake.sim.simulate import simulate


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--controller", default="hinf", choices=registry.names())
    parser.add_argument("--reference", default="setpoint3", help="setpoint1..setpoint8 or a CSV file")
    parser.add_argument("--duration", type=float, default=3.0, help="simulated seconds (default 3)")
    parser.add_argument("--out", default="out/replay", help="output folder (default out/replay)")
    args = parser.parse_args(argv)
    if not args.duration > 0:
        parser.error(f"--duration {args.duration}: must be > 0")

    meshcat = start_meshcat()  # localhost only
    print(f"Meshcat: {session_url(meshcat)}", flush=True)
    result = simulate(args.reference, controller=args.controller, duration_s=args.duration, meshcat=meshcat,
                      out=args.out, figures=False)
    rmse = result.metrics()["rmse"]
    positions = {f"theta{j + 1}": rmse[f"x{2 * j + 1}"] for j in range(4)}  # x1, x3, x5, x7
    replay = Path(args.out) / "replay.html"
    print(f"{args.controller} on {args.reference}: tracking RMSE "
          + ", ".join(f"{k} {v:.2e}" for k, v in positions.items()))
    print(f"wrote {replay} ({replay.stat().st_size / 1e6:.1f} MB): open it in any browser, offline")
    return 0


if __name__ == "__main__":
    sys.exit(main())
