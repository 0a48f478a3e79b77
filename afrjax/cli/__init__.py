"""The ``afrjax`` command line: ``afrjax COMMAND [options] [key=value ...]``.

Each command lives in its own module with ``add_parser(subparsers)`` and ``run(args)``. A
user error (:class:`~afrjax.errors.AfrjaxError`) prints one line and exits with status 2,
no traceback; warnings print as one line each. ``--help`` and ``--version`` import neither
JAX nor numpy (the command modules import what they need inside ``run``).
"""
from __future__ import annotations

import argparse
import os
import re
import sys
import warnings

from .. import __version__
from ..errors import AfrjaxError, AfrjaxWarning

#: command name -> module in this package
COMMANDS = {"simulate": "simulate", "import": "import_cmd", "identify": "identify",
            "estimate": "estimate", "balance": "balance", "demo": "demo", "fit-airflow": "fit_airflow"}


def _showwarning(message, category, filename, lineno, file=None, line=None):
    if issubclass(category, AfrjaxWarning):
        print(f"afrjax: warning: {message}", file=sys.stderr)


def build_parser() -> argparse.ArgumentParser:
    import importlib

    parser = argparse.ArgumentParser(
        prog="afrjax",
        description="Individual-cylinder A/F estimation from one wide-band lambda sensor.")
    parser.add_argument("--version", action="version", version=f"afrjax {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for module in COMMANDS.values():
        importlib.import_module(f".{module}", __name__).add_parser(sub)
    return parser


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # one line, exit 2
        self.exit(2, f"afrjax: error: {message}\n")


_OVERRIDE = re.compile(r"^[A-Za-z_][\w.\-]*=")


def split_overrides(argv: list[str]) -> tuple[list[str], list[str]]:
    """``key=value`` items (anywhere on the line) apart from the options and positionals."""
    rest, overrides = [], []
    for a in argv:
        (overrides if _OVERRIDE.match(a) else rest).append(a)
    return rest, overrides


def main(argv: list[str] | None = None) -> int:
    from .signals import interrupts_end_the_process

    with interrupts_end_the_process():  # Ctrl-C: one line, exit 130, no partial output
        return _main(argv)


def _main(argv: list[str] | None) -> int:
    argparse.ArgumentParser.error = _Parser.error  # one-line usage errors everywhere
    parser = build_parser()
    rest, overrides = split_overrides(list(sys.argv[1:] if argv is None else argv))
    try:
        args = parser.parse_args(rest)
    except SystemExit as exc:  # --help, usage errors
        return int(exc.code or 0)
    bad = getattr(args, "overrides", None)  # positionals that are neither an input nor key=value
    if bad:
        print(f"afrjax: error: argument {bad[0]!r} is neither an option nor a key=value override",
              file=sys.stderr)
        return 2
    args.overrides = overrides
    warnings.showwarning = _showwarning
    warnings.simplefilter("always", AfrjaxWarning)
    from ..io import begin_command, commit_partial, end_command, remove_partial
    from .signals import yield_to_interrupt

    begin_command()
    try:
        rc = int(args.run(args) or 0)
    except BaseException as exc:
        yield_to_interrupt()  # the failure may be the interrupt's removal of the outputs
        remove_partial()  # output appears complete or not at all
        end_command()
        return _failure(exc)
    commit_partial()
    return rc


def _failure(exc: BaseException) -> int:
    """One line and the exit status for a failed command (re-raises what is not ours)."""
    if isinstance(exc, AfrjaxError):
        print(f"afrjax: error: {exc}", file=sys.stderr)
        return 2
    if isinstance(exc, KeyboardInterrupt):  # in a worker thread, where the signal is Python's
        print("afrjax: interrupted", file=sys.stderr)
        return 130
    if isinstance(exc, BrokenPipeError):  # e.g. ``afrjax simulate ... | head``
        try:
            sys.stdout = open(os.devnull, "w")
        except OSError:
            pass
        return 0
    if isinstance(exc, MemoryError) or "RESOURCE_EXHAUSTED" in str(exc)[:200]:
        print("afrjax: error: out of memory; reduce the sizes of the job (log length, "
              "identify.population_size, identify.n_seeds)", file=sys.stderr)
        return 2
    if isinstance(exc, OSError):
        where = f"{exc.filename}: " if getattr(exc, "filename", None) else ""
        print(f"afrjax: error: {where}{exc.strerror or exc}", file=sys.stderr)
        return 2
    raise exc
