"""One module per `rig` subcommand; each defines register(subparsers)."""
