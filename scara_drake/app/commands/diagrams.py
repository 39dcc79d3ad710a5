"""``scara-drake diagrams``: the closed-loop diagrams as Graphviz ``.dot`` and ``.svg``
(:mod:`scara_drake.app.graphviz`)."""


HELP = "write the closed-loop diagrams as Graphviz .dot and .svg"


def add_arguments(p):
    p.add_argument("--out", default="diagrams", help="output directory (default: diagrams)")


def run(args) -> int:
    from scara_drake.app.graphviz import write_diagrams

    for path in write_diagrams(args.out):
        print(f"wrote {path}")
    return 0
