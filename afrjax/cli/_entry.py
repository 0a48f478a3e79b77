"""The console script's entry point (``afrjax = "afrjax.cli._entry:main"``).

Importing it makes Ctrl-C during start-up (the imports before :func:`afrjax.cli.main`
takes over) end at once with one line and status 130: nothing has been written yet. Only
the console script imports this module; ``afrjax.cli`` itself leaves the signals alone.
"""
from __future__ import annotations

import os
import signal


def _early(signum, frame):
    os.write(2, b"afrjax: interrupted\n")
    os._exit(130)


signal.signal(signal.SIGINT, _early)

from . import main as _main  # noqa: E402  (after the handler)


def main(argv: list[str] | None = None) -> int:
    """:func:`afrjax.cli.main`; once it has returned, every output is complete, so a late
    Ctrl-C is ignored (in interpreter shutdown Python would otherwise die of the signal:
    status -2 and no message)."""
    try:
        return _main(argv)
    finally:
        signal.signal(signal.SIGINT, signal.SIG_IGN)


__all__ = ["main"]
