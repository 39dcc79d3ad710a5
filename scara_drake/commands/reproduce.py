"""``scara-drake reproduce``: Tables I-X and the figures, beside the printed values."""

from scara_drake.commands.args import positive_int


def add_parser(sub):
    p = sub.add_parser("reproduce", help="regenerate the paper's Tables I-X and figures beside the printed values")
    p.add_argument("--out", required=True, help="output directory (tables/, figures/, cache/, REPRODUCTION.md)")
    p.add_argument("--quick", action="store_true", help="3 s runs and m2 changes 0, 30, 60 %% only (CI)")
    p.add_argument("--jobs", type=positive_int, default=1, help="local worker processes (default 1)")
    p.add_argument("--scheduler", default=None, help="address of a Dask distributed scheduler (optional extra)")
    p.add_argument("--variants", default=None,
                   help="comma-separated subset of: hinf, hinf-ff, flatness, computed-torque, lqr, pd")
    p.add_argument("--no-cache", action="store_true", help="recompute every run")
    p.add_argument("--doc", default=None, help="where to write REPRODUCTION.md (default OUT/REPRODUCTION.md)")
    p.add_argument("--paper-tables", default=None, help="folder of the printed tables (default ../shared/reference)")
    p.add_argument("--no-figures", action="store_true")
    p.set_defaults(func=run)


def run(args) -> int:
    import sys

    from scara_drake.reproduce import run_reproduce

    variants = [v.strip() for v in args.variants.split(",")] if args.variants else None

    def progress(line):
        print(line, flush=True, file=sys.stdout)

    summary = run_reproduce(args.out, quick=args.quick, jobs=args.jobs, scheduler=args.scheduler,
                            variants=variants, use_cache=not args.no_cache, reference_dir=args.paper_tables,
                            doc=args.doc, progress=progress, figures=not args.no_figures)
    print(f"scara-drake reproduce: {summary['runs']} runs in {summary['wall_s']:.1f} s; "
          f"tables {', '.join(f'T{n}' for n in summary['tables'] if n == int(n))} in {summary['out'] / 'tables'}; "
          f"{summary['figures']} figures; {summary['doc']}")
    return 0
