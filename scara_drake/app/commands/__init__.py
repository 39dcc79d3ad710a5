"""The subcommands of ``scara-drake``: one module each, declaring ``HELP``, ``DESCRIPTION``
(optional), ``add_arguments(p)`` and ``run(args)``; :func:`scara_drake.app.cli.build_parser`
makes each one's subparser, named after its module (``check_model``: ``check-model``)."""
