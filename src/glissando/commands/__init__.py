"""Subcommands of the ``glissando`` CLI: one module each, discovered by :mod:`glissando.cli`."""
