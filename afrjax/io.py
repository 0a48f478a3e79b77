"""Safe file writing: never overwrite without ``force``, never leave a half-written file."""
from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path

from .errors import AfrjaxError


def check_writable(path: str | os.PathLike, force: bool = False) -> Path:
    """Refuse an existing target unless ``force``; refuse a missing or non-folder parent."""
    p = Path(path)
    if p.exists() and not force:
        raise AfrjaxError(f"{p}: exists; pass --force to overwrite it")
    if p.exists() and p.is_dir():
        raise AfrjaxError(f"{p}: is a folder, not a file")
    parent = p.parent if str(p.parent) else Path(".")
    if not parent.is_dir():
        raise AfrjaxError(f"{p}: folder {parent} does not exist")
    return p


def atomic_write_text(path: str | os.PathLike, text: str, force: bool = False) -> Path:
    """Write ``text`` to ``path`` through a temporary file in the same folder."""
    p = check_writable(path, force)
    fd, tmp = tempfile.mkstemp(prefix=f".{p.name}.", dir=p.parent if str(p.parent) else ".")
    try:
        with os.fdopen(fd, "w", newline="") as fh:
            fh.write(text)
        if not force and p.exists():  # appeared meanwhile
            raise AfrjaxError(f"{p}: exists; pass --force to overwrite it")
        os.replace(tmp, p)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    return p


def write_json(path: str | os.PathLike, obj, force: bool = False) -> Path:
    return atomic_write_text(path, json.dumps(obj, indent=2, allow_nan=True) + "\n", force)


def read_text_file(path: str | os.PathLike, what: str = "text (CSV)") -> str:
    """The text of ``path``; one-line :class:`AfrjaxError` if it is missing or not text."""
    p = Path(path)
    if not p.is_file():
        raise AfrjaxError(f"{path}: no such file")
    try:
        return p.read_text()
    except UnicodeDecodeError:
        raise AfrjaxError(f"{path}: not a {what} file") from None


def read_json(path: str | os.PathLike) -> dict:
    p = Path(path)
    if not p.is_file():
        raise AfrjaxError(f"{p}: no such file")
    try:
        obj = json.loads(p.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise AfrjaxError(f"{p}: not valid JSON ({exc.__class__.__name__}: {str(exc).splitlines()[0]})") from None
    if not isinstance(obj, dict):
        raise AfrjaxError(f"{p}: expected a JSON object at the top level")
    return obj
