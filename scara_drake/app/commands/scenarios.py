"""``scara-drake scenarios``: the packaged scenarios (or those of a file), one per line."""

#: what a listing with an invalid entry exits with (every entry is still listed)
EXIT_INVALID = 2


HELP = "list the packaged scenarios (or those of a YAML file)"
DESCRIPTION = ("List the packaged scenarios, or those of a YAML file: one line each, its name and "
               "description; an invalid entry of a file is listed with its error, the valid ones still "
               f"are, and the command then exits {EXIT_INVALID} (0 when every entry is valid).")


def add_arguments(p):
    p.add_argument("file", nargs="?", default=None, help="a YAML file of named scenarios (default: the packaged ones)")
    p.add_argument("--show", default=None, metavar="NAME",
                   help="print one scenario in full, as plain YAML that loads back to the same scenario")


def run(args) -> int:
    import sys

    from scara_drake.base.errors import ScaraError, ScenarioError
    from scara_drake.sim.scenario import load_scenario, packaged_scenarios, scenario_names_in

    errors = {}
    if args.file is None:
        scenarios = packaged_scenarios()
    else:
        from scara_drake.sim.scenario import _read

        text = _read(args.file)
        names = scenario_names_in(text, f"scenario file {args.file}") or [None]
        scenarios = {}
        for name in names:  # each entry on its own: one bad entry does not hide the others
            try:
                scenarios[name or "(unnamed)"] = load_scenario(args.file, scenario_name=name)
            except ScaraError as err:
                scenarios[name or "(unnamed)"] = None
                errors[name or "(unnamed)"] = " ".join(str(err).split())
    if args.show is not None:
        if args.show not in scenarios:
            raise ScenarioError(f"no scenario {args.show!r}; choose one of {', '.join(scenarios)}")
        if args.show in errors:
            raise ScenarioError(errors[args.show])
        print(scenarios[args.show].to_plain_yaml(), end="")
        return 0
    width = max(len(n) for n in scenarios)
    for name, scenario in scenarios.items():
        if name in errors:
            print(f"{name:<{width}}  INVALID: {errors[name]}")
        else:
            print(f"{name:<{width}}  {scenario.description or scenario.reference_name}")
    if errors:
        print(f"scara-drake scenarios: {len(errors)} of {len(scenarios)} scenarios in {args.file} are invalid",
              file=sys.stderr)
        return EXIT_INVALID
    return 0
