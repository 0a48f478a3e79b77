"""User-facing errors and warnings.

A user mistake (a malformed file, a bad override, an out-of-range value) raises
:class:`AfrjaxError` with a one-line message that names the problem; the CLI prints it
without a traceback. Diagnostics that do not stop the work are :class:`AfrjaxWarning`.
"""
from __future__ import annotations


class AfrjaxError(ValueError):
    """A user error: the message is one line and says what is wrong and where."""


class AfrjaxWarning(UserWarning):
    """A diagnostic the user must see (identifiability, replaced samples, ...)."""


def check_choice(value, choices, what: str, error: type[Exception] = ValueError):
    """``value`` if it is one of ``choices``; else ``error`` with a one-line message naming
    ``what`` and the choices (the one owner of the library's ``check_*`` helpers)."""
    if value not in choices:
        raise error(f"unknown {what} {value!r}; expected one of {tuple(choices)}")
    return value
