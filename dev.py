#!/usr/bin/env python3
"""Set up a local virtual environment (``.venv``) and run afrjax's main jobs.

    python3 dev.py demo [ARGS...]   # set up, then ``afrjax demo ARGS...``
    python3 dev.py test [ARGS...]   # set up with the dev extras, then the test suite

The environment is created on first use and reused afterwards; it is reinstalled only
when ``pyproject.toml`` changes. Needs nothing but Python >= 3.11 with pip and venv.
"""
from __future__ import annotations

import hashlib
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent
VENV = ROOT / ".venv"
BIN = VENV / ("Scripts" if os.name == "nt" else "bin")
PY = BIN / ("python.exe" if os.name == "nt" else "python")


def _run(cmd: list[str], **kw) -> int:
    return subprocess.call([str(c) for c in cmd], cwd=ROOT, **kw)


def ensure_env(extra: str) -> None:
    if sys.version_info < (3, 11):
        sys.exit(f"dev.py: Python >= 3.11 is needed, this is {sys.version.split()[0]}")
    if not PY.exists():
        print(f"dev.py: creating virtual environment in {VENV}", flush=True)
        if _run([sys.executable, "-m", "venv", VENV]) != 0:
            sys.exit("dev.py: could not create the virtual environment")
    digest = hashlib.sha256((ROOT / "pyproject.toml").read_bytes()).hexdigest()[:16]
    stamp = VENV / f".afrjax-{extra or 'base'}-{digest}"
    if stamp.exists():
        return
    target = f".[{extra}]" if extra else "."
    print(f"dev.py: installing afrjax{'[' + extra + ']' if extra else ''} into .venv", flush=True)
    rc = _run([PY, "-m", "pip", "install", "--quiet", "--disable-pip-version-check",
               "-e", target])
    if rc != 0:
        sys.exit("dev.py: pip install failed (see above)")
    for old in VENV.glob(f".afrjax-{extra or 'base'}-*"):
        old.unlink()
    stamp.touch()


def main(argv: list[str]) -> int:
    if not argv or argv[0] not in {"demo", "test", "setup"}:
        print(__doc__.strip())
        return 2
    job, rest = argv[0], argv[1:]
    if job == "demo":
        ensure_env("")
        return _run([BIN / "afrjax", "demo", *rest])
    ensure_env("dev")
    if job == "setup":
        return 0
    return _run([PY, "-m", "pytest", "-n", "2", *rest])


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
