"""The subcommands of ``scara-drake``: one module each, with ``add_parser(sub)`` and ``run(args)``."""
