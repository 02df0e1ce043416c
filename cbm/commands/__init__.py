"""One module per `cbm` subcommand; each defines register(subparsers)."""
