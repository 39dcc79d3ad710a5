"""Layer app: what a user runs: the command line and its subcommands, teleoperation, Meshcat, the diagrams."""
