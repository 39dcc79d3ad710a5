"""``scara-drake build-kernels``: compile the per-sample kernels ahead of time (numba.pycc)."""

from scara_drake.app.commands.args import name_text

HELP = "compile the per-sample kernels (model, Riccati, filter, laws) ahead of time"
DESCRIPTION = ("Compile the per-sample kernels (scara_drake.kernels.compiled.ENTRY_POINTS) into a C extension "
               "with numba.pycc. Simulations then load it instead of numba and LLVM (~120 MiB less memory). "
               "Needs numba, a C compiler and the Python headers; without the module the JIT kernels run.")


def add_arguments(p):
    p.add_argument("--dir", type=name_text, default=None,
                   help="folder for the module (default: $SCARA_DRAKE_COMPILED_DIR, else the package's __pycache__)")
    p.add_argument("--force", action="store_true", help="rebuild even when the module is up to date")
    p.add_argument("--check", action="store_true",
                   help="build nothing: exit 0 when an up-to-date module exists, else 1")


def run(args) -> int:
    from scara_drake.kernels.compiled import build, load, module_path

    path = module_path(args.dir)
    if args.check:
        ok = load(args.dir) is not None
        print(f"{path}: {'up to date' if ok else 'missing (the JIT kernels run)'}")
        return 0 if ok else 1
    path, seconds = build(args.dir, force=args.force)
    print(f"{path}: " + (f"built in {seconds:.1f} s" if seconds else "up to date"))
    return 0
