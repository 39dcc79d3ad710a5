"""A table under the SCARA and a 1 kg box carried by its tool: Drake model directives in a scenario.

The scenario (``examples/table_and_box.yaml``) adds two models to the station's
MultibodyPlant with ``add_model`` / ``add_weld`` directives, as Drake's hardware stations do:
a table top welded to the world and a 1 kg box welded under the tool. The SCARA still comes
from its URDF and keeps its own ports (``x`` is its state alone). The box is a payload the
controller's model and filter do not know: the run shows the loop still tracks, and by how
much the box costs, beside the same run without the models.

Run: ``python examples/table_and_box.py [--duration 5] [--out out/table_and_box]``
(or ``scara-drake simulate --scenario examples/table_and_box.yaml --out out/table_and_box``)
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from scara_drake.sim.scenario import load_scenario
from scara_drake.sim.simulate import simulate

SCENARIO = Path(__file__).resolve().parent / "table_and_box.yaml"
POSITIONS = ("x1", "x3", "x5", "x7")


def run(duration: float = 5.0, out=None) -> dict:
    """Worst second-half position RMSE with the table and the box, and without them."""
    scenario = load_scenario(SCENARIO).replace(duration_s=duration)
    with_box = simulate(scenario, out=out, figures=out is not None).metrics()
    without = simulate(scenario.replace(directives=[]), figures=False).metrics()
    return {"with_box": max(with_box["rmse_second_half"][k] for k in POSITIONS),
            "without": max(without["rmse_second_half"][k] for k in POSITIONS),
            "rmse_second_half": with_box["rmse_second_half"], "finite": with_box["finite"]}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--duration", type=float, default=5.0, help="simulated seconds (default 5)")
    parser.add_argument("--out", default=None, help="write the run's results and figures here")
    args = parser.parse_args(argv)
    if not args.duration > 0:
        parser.error(f"--duration {args.duration}: must be > 0")
    m = run(args.duration, args.out)
    print(f"hinf on setpoint3, {args.duration:g} s, a table and a 1 kg box on the tool: worst 2nd-half position "
          f"RMSE {m['with_box']:.2e} rad or m (without them: {m['without']:.2e})")
    if args.out:
        print(f"wrote the results and figures in {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
