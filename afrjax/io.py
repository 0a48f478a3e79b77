"""Safe file writing: never overwrite an input or, without ``force``, any file; never leave
a half-written file.

Every file is written through a temporary file in the same folder and renamed into place,
with the mode the umask gives (like any other tool). What a command has started but not
finished (temporary files, a new run folder) is registered as *partial* and removed by
:func:`remove_partial` when the command fails or is interrupted, so that output appears
complete or not at all.
"""
from __future__ import annotations

import json
import os
import shutil
import tempfile
import threading
from pathlib import Path

from .errors import AfrjaxError

_PARTIAL: dict[Path, bool] = {}  # path -> remove the folder itself (else only its contents)
_LOCK = threading.Lock()
#: the command's state: "idle" (no command: the Python API), "running" (its new files stay
#: partial until it ends), "committed" (it finished: what it wrote stays), "ended" (an error
#: or an interrupt removed its outputs: a writer still running must not put a file in place)
_STATE = {"command": "idle"}


def begin_command() -> None:
    """A command starts: the new files it writes count as partial until :func:`commit_partial`
    (an interrupt after a file is in place but before the command ends removes it too)."""
    with _LOCK:
        _STATE["command"] = "running"


def interrupt_command() -> bool:
    """An interrupt arrived: end the running command (its writers put nothing in place from
    now on; :func:`remove_partial` removes what it wrote), unless it has finished already
    (:func:`commit_partial`: its outputs are complete and it is returning, so the interrupt
    ends nothing). **Returns:** whether the process is to end as interrupted."""
    with _LOCK:
        if _STATE["command"] == "committed":
            return False
        if _STATE["command"] == "running":
            _STATE["command"] = "ended"
        return True


def register_partial(path: str | os.PathLike, *, keep_folder: bool = False) -> None:
    """Mark ``path`` (a file or a run folder) as not finished yet."""
    with _LOCK:
        _PARTIAL[Path(path)] = not keep_folder


def discard_partial(path: str | os.PathLike) -> None:
    with _LOCK:
        _PARTIAL.pop(Path(path), None)


def commit_partial() -> None:
    """The command finished: what it wrote stays."""
    with _LOCK:
        _PARTIAL.clear()
        if _STATE["command"] == "running":
            _STATE["command"] = "committed"


def end_command() -> None:
    """The command's failure has been handled (its outputs removed): files written from now
    on are the Python API's again."""
    with _LOCK:
        _STATE["command"] = "idle"


def remove_partial() -> None:
    """Remove every unfinished output (on an error or an interrupt); never raises. A
    command's writers that are still running put nothing in place afterwards."""
    with _LOCK:
        items = list(_PARTIAL.items())
        _PARTIAL.clear()
        if _STATE["command"] == "running":
            _STATE["command"] = "ended"
    for p, remove_self in items:
        try:
            if p.is_dir() and not p.is_symlink():
                if remove_self:
                    # a writer still running (an interrupt's cleanup runs beside it) may add a
                    # file between rmtree's listing and its rmdir: again until the folder is gone
                    for _ in range(100):
                        shutil.rmtree(p, ignore_errors=True)
                        if not p.exists():
                            break
                else:
                    for child in p.iterdir():
                        if child.is_dir() and not child.is_symlink():
                            shutil.rmtree(child, ignore_errors=True)
                        else:
                            child.unlink(missing_ok=True)
            else:
                p.unlink(missing_ok=True)
        except OSError:
            pass


def _same(a: Path, b: Path) -> bool:
    try:
        if a.exists() and b.exists():
            return os.path.samefile(a, b)  # also hard links
    except OSError:
        pass
    return os.path.realpath(a) == os.path.realpath(b)


def check_writable(path: str | os.PathLike, force: bool = False, inputs=()) -> Path:
    """Refuse an output that is one of the command's ``inputs`` (also through links or
    ``..``, with or without ``force``), an existing target unless ``force``, and a
    missing, non-folder or unwritable parent."""
    p = Path(path)
    for src in inputs:
        if src is not None and _same(p, Path(src)):
            raise AfrjaxError(f"{p}: is the input {src}; choose another output (an input is never overwritten)")
    if p.exists() and p.is_dir():
        raise AfrjaxError(f"{p}: is a folder, not a file")
    if p.exists() and not force:
        raise AfrjaxError(f"{p}: exists; pass --force to overwrite it")
    parent = p.parent if str(p.parent) else Path(".")
    if not parent.is_dir():
        raise AfrjaxError(f"{p}: folder {parent} does not exist")
    try:  # a real probe: permissions, read-only file systems, root's special folders
        tempfile.TemporaryFile(dir=parent).close()
    except OSError as exc:
        raise AfrjaxError(f"{p}: cannot write in folder {parent} ({exc.strerror})") from None
    return p


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def atomic_write_text(path: str | os.PathLike, text: str, force: bool = False) -> Path:
    """Write ``text`` to ``path`` through a temporary file in the same folder."""
    p = check_writable(path, force)
    try:
        fd, tmp = tempfile.mkstemp(prefix=f".{p.name}.", dir=p.parent if str(p.parent) else ".")
    except OSError as exc:
        raise AfrjaxError(f"{p}: cannot write ({exc.strerror})") from None
    register_partial(tmp)
    try:
        os.fchmod(fd, 0o666 & ~_umask())
        with os.fdopen(fd, "w", newline="") as fh:
            fh.write(text)
        existed = p.exists()
        if not force and existed:  # appeared meanwhile
            raise AfrjaxError(f"{p}: exists; pass --force to overwrite it")
        # in place and registered in one step against remove_partial (an interrupt's watcher
        # thread): either the file is in place and partial before it removes the outputs,
        # or it is not put in place at all
        with _LOCK:
            if _STATE["command"] == "ended":
                raise AfrjaxError(f"{p}: not written: the command ended (interrupted or failed)")
            os.replace(tmp, p)
            if _STATE["command"] == "running" and not existed:  # a new file of a command: partial until it ends
                _PARTIAL[p] = True
    except OSError as exc:
        raise AfrjaxError(f"{p}: cannot write ({exc.strerror})") from None
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
        discard_partial(tmp)
    return p


def write_json(path: str | os.PathLike, obj, force: bool = False) -> Path:
    return atomic_write_text(path, json.dumps(obj, indent=2, allow_nan=True) + "\n", force)


def read_json(path: str | os.PathLike) -> dict:
    p = Path(path)
    if not p.is_file():
        raise AfrjaxError(f"{p}: no such file")
    try:
        obj = json.loads(p.read_text(encoding="utf-8-sig"))
    except OSError as exc:
        raise AfrjaxError(f"{p}: cannot read ({exc.strerror})") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise AfrjaxError(f"{p}: not valid JSON ({exc.__class__.__name__}: {str(exc).splitlines()[0]})") from None
    if not isinstance(obj, dict):
        raise AfrjaxError(f"{p}: expected a JSON object at the top level")
    return obj
