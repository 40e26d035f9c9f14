"""The ``glissando`` command line.

Each subcommand lives in its own module under :mod:`glissando.commands` and exposes
``register(subparsers)``, which adds an ``argparse`` sub-parser whose ``func`` default receives the
parsed arguments and returns an exit code. Command modules import heavy dependencies (torch, the
renderer) only inside ``func``, so ``glissando --help`` stays fast.

``python -m glissando.cli ...`` and the ``glissando`` console script are the same program.

Warnings (Python's ``warnings``, from the library or a dependency) reach the user as a command
line tool gives them: one line each on stderr, ``glissando COMMAND: warning: MESSAGE``, without
the source file, line or warning class (:func:`show_warning`); a command's ``--quiet`` silences
them.
"""

from __future__ import annotations

import argparse
import importlib
import pkgutil
import re
import sys
import warnings
from collections.abc import Sequence

from glissando import __version__
from glissando.errors import UserError, write_crash_report

SUPPRESS_HELP = "show the full traceback of an unexpected error"


class ArgumentParser(argparse.ArgumentParser):
    """``argparse.ArgumentParser`` that reads every negative number as a value, not an option:
    argparse's own rule knows only ``-5`` and ``-.5``, so ``--intrinsics 577.5 577.5 1e9 -1e9``
    was "expected 4 arguments". Sub-parsers are of the same class."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self._negative_number_matcher = re.compile(
            r"^-(\d+\.?\d*|\.\d+)([eE][-+]?\d+)?$|^-(inf|infinity|nan)$", re.IGNORECASE
        )


def _command_modules() -> list[str]:
    import glissando.commands as commands

    return sorted(
        m.name for m in pkgutil.iter_modules(commands.__path__) if not m.name.startswith("_")
    )


def build_parser() -> argparse.ArgumentParser:
    parser = ArgumentParser(
        prog="glissando",
        description=(
            "Category-level 6D pose, metric size and 3D shape from a single RGB image "
            "(Glissando-Net). Run `glissando COMMAND --help` for each command."
        ),
    )
    parser.add_argument("--version", action="version", version=f"glissando {__version__}")
    parser.add_argument(
        "--debug",
        action="store_true",
        help="show the full traceback of an unexpected error instead of writing it to a file",
    )
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in _command_modules():
        module = importlib.import_module(f"glissando.commands.{name}")
        module.register(subparsers)
    # `--debug` is accepted after the command too (`glissando predict ... --debug`); SUPPRESS keeps
    # a sub-parser from resetting the top-level value when the flag is not repeated there.
    for sub in subparsers.choices.values():
        sub.add_argument(
            "--debug", action="store_true", default=argparse.SUPPRESS, help=SUPPRESS_HELP
        )
    return parser


def warning_line(command: str, message) -> str:
    """``glissando COMMAND: warning: MESSAGE`` on one line (newlines in ``message`` folded)."""
    text = " ".join(str(message).split())
    return f"glissando {command}: warning: {text}"


def show_warning(command: str):
    """A ``warnings.showwarning`` replacement that writes :func:`warning_line` to stderr."""

    def show(message, category, filename, lineno, file=None, line=None):
        print(warning_line(command, message), file=sys.stderr if file is None else file)

    return show


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if getattr(args, "func", None) is None:
        parser.print_help()
        return 0 if args.command is None else 2
    with warnings.catch_warnings():
        if getattr(args, "quiet", False):
            warnings.simplefilter("ignore")
        else:
            warnings.showwarning = show_warning(args.command)
        return _run(args, argv)


def _run(args: argparse.Namespace, argv: Sequence[str] | None) -> int:
    """The command's exit code: its own, 2 for a ``UserError``, 1 for a bug (trace to a file)."""
    try:
        return int(args.func(args) or 0)
    except UserError as err:
        print(f"glissando {args.command}: error: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"glissando {args.command}: interrupted", file=sys.stderr)
        return 130
    except Exception as err:  # noqa: BLE001 - the last line of defence: one line, trace to a file
        if args.debug:
            raise
        where = write_crash_report(args.command, argv)
        print(
            f"glissando {args.command}: internal error: {type(err).__name__}: {err} "
            f"(this is a bug; the full trace is in {where}; --debug shows it here)",
            file=sys.stderr,
        )
        return 1


if __name__ == "__main__":
    sys.exit(main())
