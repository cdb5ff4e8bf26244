"""Subcommands of the `gpmpc` command line, one module each with `add_parser` and `run`."""
