"""``scara-drake bench``: the performance figures and their ratios, measured in one run."""

import sys

from scara_drake.app.commands.args import name_text

HELP = "benchmark the control step and the closed loop (figures and ratios)"


def add_arguments(p):
    p.add_argument("--json", type=name_text, default=None, help="also write the results to this JSON file")
    p.add_argument("--quick", action="store_true", help="fewer updates and 2 s loops (smoke run)")


def run(args) -> int:
    from pathlib import Path

    from scara_drake.base.io import check_output_file, ensure_writable_dir
    from scara_drake.perf import bench

    if args.json:  # checked before the minutes of measuring, not after
        check_output_file(Path(args.json), "--json file")
    # the stages on stderr: stdout is the table (and its first line the table's)
    results = bench.run(quick=args.quick, progress=lambda line: print(line, file=sys.stderr, flush=True))
    print(bench.format_table(results))
    if args.json:
        ensure_writable_dir(Path(args.json).parent)
        bench.write_json(results, args.json)
        print(f"wrote {args.json}")
    return 0
