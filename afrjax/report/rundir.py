"""Run folders: every run writes into a new folder and never touches an earlier one."""
from __future__ import annotations

import datetime as _dt
import json
import os
import platform
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from omegaconf import DictConfig, OmegaConf

from ..errors import AfrjaxError
from ..io import atomic_write_text, register_partial


def _jsonable(x):
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, (np.ndarray, np.generic)) or hasattr(x, "__array__"):
        arr = np.asarray(x)
        return arr.item() if arr.ndim == 0 else arr.tolist()
    return x


@dataclass(frozen=True)
class RunDir:
    """A run folder; files are written once (``force`` is never used inside a run)."""

    path: Path

    def file(self, name: str) -> Path:
        return self.path / name

    def write_text(self, name: str, text: str) -> Path:
        return atomic_write_text(self.path / name, text)

    def write_json(self, name: str, obj) -> Path:
        return self.write_text(name, json.dumps(_jsonable(obj), indent=2, allow_nan=True) + "\n")

    def write_config(self, cfg: DictConfig, overrides=()) -> Path:
        text = OmegaConf.to_yaml(cfg, resolve=True)
        header = "# afrjax run config\n" + "".join(f"# override: {o}\n" for o in overrides)
        return self.write_text("config.yaml", header + text)

    def savefig(self, fig, name: str) -> Path:
        p = self.path / name
        if p.exists():
            raise AfrjaxError(f"{p}: exists")
        fig.savefig(p, dpi=110, bbox_inches="tight")
        return p


def machine_info() -> dict:
    import jax

    return {"platform": platform.platform(), "processor": platform.processor() or platform.machine(),
            "cpu_count": os.cpu_count(), "python": platform.python_version(), "jax": jax.__version__,
            "devices": [str(d) for d in jax.devices()]}


def new_run_dir(name: str, root: str | os.PathLike = "runs", out: str | os.PathLike | None = None) -> RunDir:
    """A fresh folder ``root/name-YYYYmmdd-HHMMSS`` (suffixed ``-2``, ``-3``... if taken).

    With ``out`` given, that folder is used instead; it must not exist yet or be empty.
    """
    try:
        if out is not None:
            p = Path(out)
            if p.exists() and (not p.is_dir() or any(p.iterdir())):
                raise AfrjaxError(f"{p}: exists and is not an empty folder; choose a new --out")
            existed = p.is_dir()
            p.mkdir(parents=True, exist_ok=True)
            register_partial(p, keep_folder=existed)  # removed if the command does not finish
            return RunDir(p)
        root = Path(root)
        root.mkdir(parents=True, exist_ok=True)
        stamp = _dt.datetime.now().strftime("%Y%m%d-%H%M%S")
        for i in range(1, 1000):
            p = root / (f"{name}-{stamp}" + (f"-{i}" if i > 1 else ""))
            try:
                p.mkdir()
                register_partial(p)
                return RunDir(p)
            except FileExistsError:
                continue
    except OSError as exc:
        raise AfrjaxError(f"{out if out is not None else root}: cannot create the run folder "
                          f"({exc.strerror})") from None
    raise AfrjaxError(f"{root}: cannot create a new run folder for {name!r}")
