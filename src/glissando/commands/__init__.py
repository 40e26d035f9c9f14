"""Subcommands of the ``glissando`` CLI: one module each, discovered by :mod:`glissando.cli`."""

from __future__ import annotations


def add_set_argument(parser, help: str) -> None:
    """The ``--set KEY=VALUE ...`` option (repeatable), collected in ``args.overrides``."""
    parser.add_argument(
        "--set",
        dest="overrides",
        nargs="+",
        action="extend",
        default=[],
        metavar="KEY=VALUE",
        help=help,
    )
