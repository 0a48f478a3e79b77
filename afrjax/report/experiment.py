"""The frame of an experiment script: overrides in, a new run folder out, one-line errors."""
from __future__ import annotations

import sys
import time
from collections.abc import Callable, Sequence

from omegaconf import DictConfig

from ..errors import AfrjaxError
from .rundir import RunDir, machine_info, new_run_dir


def start(name: str, argv: Sequence[str], *, defaults: Sequence[str] = (), root: str = "runs"
          ) -> tuple[DictConfig, RunDir]:
    """Parse ``key=value`` overrides (and ``--root DIR``), load the config, open a run folder.

    ``defaults`` are the experiment's own overrides, applied before the user's. The run
    folder gets ``config.yaml`` (with the overrides) at once.
    """
    from .._jax import enable_compilation_cache, set_precision
    from ..config import load_config

    args = list(argv)
    if "--root" in args:
        i = args.index("--root")
        if i + 1 >= len(args):
            raise AfrjaxError("--root needs a folder")
        root = args[i + 1]
        del args[i:i + 2]
    bad = [a for a in args if "=" not in a]
    if bad:
        raise AfrjaxError(f"unexpected argument {bad[0]!r}; experiments take key=value overrides and --root DIR")
    cfg = load_config([*defaults, *args])
    set_precision(cfg.precision)
    enable_compilation_cache()
    run = new_run_dir(name, root)
    run.write_config(cfg, [*defaults, *args])
    return cfg, run


def run_experiment(name: str, body: Callable[[DictConfig, RunDir], dict], argv: Sequence[str] | None = None,
                   *, defaults: Sequence[str] = ()) -> int:
    """Run ``body(cfg, run) -> metrics`` in a fresh run folder; write ``metrics.json``.

    A user error prints one line and returns 2 (no traceback).
    """
    argv = sys.argv[1:] if argv is None else argv
    try:
        cfg, run = start(name, argv, defaults=defaults)
        t0 = time.perf_counter()
        metrics = body(cfg, run)
        metrics = {"experiment": name, **metrics, "wall_s": time.perf_counter() - t0,
                   "machine": machine_info()}
        run.write_json("metrics.json", metrics)
    except AfrjaxError as exc:
        print(f"{name}: error: {exc}", file=sys.stderr)
        return 2
    print(f"{name}: wrote {run.path}")
    return 0
