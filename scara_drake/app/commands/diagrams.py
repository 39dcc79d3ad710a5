"""``scara-drake diagrams``: the closed-loop diagrams as Graphviz ``.dot`` and ``.svg``
(:mod:`scara_drake.app.graphviz`)."""


def add_parser(sub):
    p = sub.add_parser("diagrams", help="write the closed-loop diagrams as Graphviz .dot and .svg")
    p.add_argument("--out", default="diagrams", help="output directory (default: diagrams)")
    p.set_defaults(func=run)


def run(args) -> int:
    from scara_drake.app.graphviz import write_diagrams

    for path in write_diagrams(args.out):
        print(f"wrote {path}")
    return 0
