"""One module per `tether` subcommand: each has add_arguments(parser) and run(args)."""
