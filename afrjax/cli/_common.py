"""Helpers shared by the commands."""
from __future__ import annotations

import argparse
from typing import TYPE_CHECKING

if TYPE_CHECKING:  # omegaconf loads in setup(): --help and --version stay instant
    from omegaconf import DictConfig


def add_overrides(p: argparse.ArgumentParser) -> None:
    p.add_argument("overrides", nargs="*", metavar="key=value",
                   help="config overrides, anywhere on the line, e.g. sensor.noise_std=0 "
                        "engine.speed_rpm=2000")


def add_force(p: argparse.ArgumentParser) -> None:
    p.add_argument("--force", action="store_true", help="overwrite an existing output file")


#: the arguments of any command that name an input file
INPUT_ARGS = ("log", "measurement", "params", "sensor")


def check_out(args):
    """Check ``args.out`` before the work: never an input of the command (also through
    links or ``..``), not existing unless ``--force``, in a writable folder."""
    from ..io import check_writable

    return check_writable(args.out, getattr(args, "force", False),
                          inputs=[getattr(args, a, None) for a in INPUT_ARGS])


def setup(overrides) -> DictConfig:
    """Load the config and set up JAX (precision, persistent compilation cache)."""
    from .._jax import enable_compilation_cache, set_precision
    from ..config import load_config

    cfg = load_config(overrides)
    set_precision(cfg.precision)
    enable_compilation_cache()
    return cfg


def add_logs(p: argparse.ArgumentParser) -> None:
    """The ``LOG`` positional of ``identify`` and ``estimate``: one log, or several logs
    and folders of logs (then ``--out`` names a folder; see :func:`log_paths`)."""
    p.add_argument("log", nargs="+", metavar="LOG",
                   help="event log (CSV), or an MDF4/MDF3 or time-based CSV measurement (imported "
                        "with the channels.* map); several logs or a folder of logs: one output "
                        "per log in the folder --out, named after the log")


def log_paths(args) -> list | None:
    """The logs of a several-log call, or ``None`` for the one-log form (one positional
    that is not a folder; ``args.log`` becomes that path).

    A folder stands for its logs (``*.csv`` and the MDF suffixes, sorted, hidden files
    left out). After the first, a positional that neither exists nor ends like a log is
    refused as a malformed override (``sensor.noise_std:0``). A missing log is not refused
    here: it fails alone when read.
    """
    from pathlib import Path

    from ..data.measurement import MDF_SUFFIXES
    from ..errors import AfrjaxError

    suffixes = (".csv", *MDF_SUFFIXES)
    first, *more = args.log
    for a in more:
        if not Path(a).exists() and Path(a).suffix.lower() not in suffixes:
            raise AfrjaxError(f"argument {a!r} is neither an option nor a key=value override")
    if not more and not Path(first).is_dir():
        args.log = first
        return None
    paths = []
    for a in args.log:
        p = Path(a)
        if p.is_dir():
            found = sorted(q for q in p.iterdir() if q.suffix.lower() in suffixes
                           and not q.name.startswith(".") and q.is_file())
            if not found:
                raise AfrjaxError(f"{p}: a folder with no logs ({', '.join('*' + s for s in suffixes)})")
            paths += found
        else:
            paths.append(p)
    return paths


def check_out_folder(args, logs: list, suffix: str) -> list:
    """The output of each of ``logs`` in the folder ``args.out`` (``<log name><suffix>``),
    checked before the work as :func:`check_out` checks one: never an input, not existing
    unless ``--force``, no two logs to the same file; the folder exists or its parent is
    writable (it is made when the first file is written). **Returns:** the paths."""
    from pathlib import Path

    from ..errors import AfrjaxError
    from ..io import check_writable

    out = Path(args.out)
    inputs = [*logs, *(getattr(args, a, None) for a in INPUT_ARGS if a != "log")]
    if out.exists() and not out.is_dir():
        raise AfrjaxError(f"{out}: is a file; with several logs --out names a folder")
    if not out.exists():
        check_writable(out, False, inputs=inputs)
    targets: dict = {}
    for log in logs:
        target = out / (Path(log).stem + suffix)
        if target in targets:
            raise AfrjaxError(f"{targets[target]} and {log} would both write {target}; rename one")
        targets[target] = log
        if out.exists():
            check_writable(target, getattr(args, "force", False), inputs=inputs)
    return list(targets)


def skip_failed(path, exc: BaseException) -> None:
    """One line for a log of a several-log call that failed (it is skipped)."""
    import sys

    msg = str(exc) if not isinstance(exc, OSError) else (exc.strerror or str(exc))
    if not msg.startswith(str(path)):
        msg = f"{path}: {msg}"
    print(f"afrjax: error: {msg} (skipped)", file=sys.stderr)

