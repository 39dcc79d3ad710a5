"""``scara-drake scenarios``: the packaged scenarios (or those of a file), one per line."""


def add_parser(sub):
    p = sub.add_parser("scenarios", help="list the packaged scenarios (or those of a YAML file)")
    p.add_argument("file", nargs="?", default=None, help="a YAML file of named scenarios (default: the packaged ones)")
    p.add_argument("--show", default=None, metavar="NAME", help="print one scenario in full, as YAML")
    p.set_defaults(func=run)


def run(args) -> int:
    from scara_drake.scenario import load_scenario, packaged_scenarios, scenario_names_in

    if args.file is None:
        scenarios = packaged_scenarios()
    else:
        from scara_drake.scenario import _read

        text = _read(args.file)
        names = scenario_names_in(text, f"scenario file {args.file}") or [None]
        scenarios = {name or "(unnamed)": load_scenario(args.file, scenario_name=name) for name in names}
    if args.show is not None:
        if args.show not in scenarios:
            from scara_drake.errors import ScenarioError

            raise ScenarioError(f"no scenario {args.show!r}; choose one of {', '.join(scenarios)}")
        print(scenarios[args.show].to_yaml(), end="")
        return 0
    width = max(len(n) for n in scenarios)
    for name, scenario in scenarios.items():
        print(f"{name:<{width}}  {scenario.description or scenario.reference}")
    return 0
