"""``scara-drake reproduce``: Tables I-X and the figures, beside the printed values."""

from scara_drake.app.commands.args import MAX_JOBS, add_scenario_argument, jobs_int, name_text

HELP = "regenerate the paper's Tables I-X and figures beside the printed values"


def add_arguments(p):
    from scara_drake.control import registry

    p.add_argument("--out", required=True, help="output directory (tables/, figures/, cache/, REPRODUCTION.md)")
    p.add_argument("--quick", action="store_true", help="3 s runs and m2 changes 0, 30, 60 %% only (CI)")
    p.add_argument("--jobs", type=jobs_int, default=1, help=f"local worker processes, 1..{MAX_JOBS} (default 1)")
    p.add_argument("--scheduler", type=name_text, default=None,
                   help="address of a trusted Dask distributed scheduler (optional extra; Dask unpickles what it "
                        "receives)")
    p.add_argument("--variants", default=None,
                   help=f"comma-separated subset of the controllers: {', '.join(registry.names())}")
    add_scenario_argument(p, "the scenario every run starts from (its robot, noise, seed; default: the defaults); "
                            "each run sets its own reference, controller and duration")
    p.add_argument("--no-cache", action="store_true", help="recompute every run")
    p.add_argument("--doc", type=name_text, default=None,
                   help="where to write REPRODUCTION.md (default OUT/REPRODUCTION.md)")
    p.add_argument("--bench", type=name_text, default=None, metavar="FILE.json",
                   help="the JSON of scara-drake bench, for the computational-simplicity claim (default: "
                        "bench.json beside the document, if there is one)")
    p.add_argument("--paper-tables", type=name_text, default=None,
                   help="folder of the printed tables (default: the copy shipped with the package)")
    studies = p.add_mutually_exclusive_group()
    studies.add_argument("--studies", dest="studies", action="store_true", default=None,
                         help="also run the robustness studies (equal-bandwidth comparison, rho sweep); the default "
                              "without --variants")
    studies.add_argument("--no-studies", dest="studies", action="store_false",
                         help="only the tables of the controllers")
    p.add_argument("--no-figures", action="store_true")
    p.add_argument("--figure-format", default="png", choices=("png", "svg", "pdf"),
                   help="format of the figures (default png)")


def run(args) -> int:
    from scara_drake.sim.scenario import resolve_scenario
    from scara_drake.studies.reproduce import run_reproduce

    variants = None
    if args.variants is not None:
        variants = [v.strip() for v in args.variants.split(",")]
        if not any(variants) or not all(variants):
            from scara_drake.base.errors import ConfigError

            raise ConfigError(f"--variants {args.variants!r}: a comma-separated list of controller names, none empty "
                              f"(omit --variants for all of them)")
        variants = list(dict.fromkeys(variants))  # a name given twice runs once
    base = resolve_scenario(args.scenario) if args.scenario else None
    summary = run_reproduce(args.out, quick=args.quick, jobs=args.jobs, scheduler=args.scheduler,
                            variants=variants, use_cache=not args.no_cache, reference_dir=args.paper_tables,
                            doc=args.doc, progress=lambda line: print(line, flush=True),
                            figures=not args.no_figures, base=base, figure_format=args.figure_format,
                            studies=args.studies, bench=args.bench)
    printed = ", ".join(f"T{n}" for n in summary["tables"] if n == int(n))
    print(f"scara-drake reproduce: {summary['runs']} runs in {summary['wall_s']:.1f} s; "
          + (f"tables {printed} beside the paper's" if printed else "tables (the paper prints none for these "
             "controllers: hinf and flatness have paper columns)")
          + f" in {summary['out'] / 'tables'}; "
          f"{summary['figures']} figures; {summary['doc']}")
    for claim in summary["claims"]:
        print(f"claim: {claim['claim']}: " + "; ".join(f"{v} {verdict}" for v, verdict in claim["verdicts"].items()))
    return 0
