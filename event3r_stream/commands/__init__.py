"""CLI subcommands: one module each, discovered by :mod:`event3r_stream.cli`."""
