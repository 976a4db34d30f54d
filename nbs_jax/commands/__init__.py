"""`nbs` subcommands: one module each, defining `add_arguments(parser)` and `run(args)`."""
