"""``scara-drake bench``: the performance figures and their ratios, measured in one run."""


def add_parser(sub):
    p = sub.add_parser("bench", help="benchmark the control step and the closed loop (figures and ratios)")
    p.add_argument("--json", default=None, help="also write the results to this JSON file")
    p.add_argument("--quick", action="store_true", help="fewer updates and 2 s loops (smoke run)")
    p.set_defaults(func=run)


def run(args) -> int:
    from pathlib import Path

    from scara_drake import bench
    from scara_drake.io import ensure_writable_dir

    if args.json:
        ensure_writable_dir(Path(args.json).resolve().parent)
    results = bench.run(quick=args.quick)
    print(bench.format_table(results))
    if args.json:
        bench.write_json(results, args.json)
        print(f"wrote {args.json}")
    return 0
