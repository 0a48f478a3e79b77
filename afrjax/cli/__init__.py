"""The ``afrjax`` command line: ``afrjax COMMAND [options] [key=value ...]``.

Each command lives in its own module with ``add_parser(subparsers)`` and ``run(args)``. A
user error (:class:`~afrjax.errors.AfrjaxError`) prints one line and exits with status 2,
no traceback; warnings print as one line each.
"""
from __future__ import annotations

import argparse
import sys
import warnings

from ..errors import AfrjaxError, AfrjaxWarning

COMMANDS = ("simulate", "identify", "demo")


def _showwarning(message, category, filename, lineno, file=None, line=None):
    if issubclass(category, AfrjaxWarning):
        print(f"afrjax: warning: {message}", file=sys.stderr)


def build_parser() -> argparse.ArgumentParser:
    import importlib

    parser = argparse.ArgumentParser(
        prog="afrjax",
        description="Individual-cylinder A/F estimation from one wide-band lambda sensor.")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for name in COMMANDS:
        importlib.import_module(f".{name}", __name__).add_parser(sub)
    return parser


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # one line, exit 2
        self.exit(2, f"afrjax: error: {message}\n")


def main(argv: list[str] | None = None) -> int:
    argparse.ArgumentParser.error = _Parser.error  # one-line usage errors everywhere
    parser = build_parser()
    args = parser.parse_args(argv)
    warnings.showwarning = _showwarning
    warnings.simplefilter("always", AfrjaxWarning)
    try:
        return int(args.run(args) or 0)
    except AfrjaxError as exc:
        print(f"afrjax: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("afrjax: interrupted", file=sys.stderr)
        return 130
