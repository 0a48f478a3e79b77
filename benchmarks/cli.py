"""Whole-process times: ``afrjax identify`` against the plain scipy script, as a user runs them.

Jobs (each a fresh process, wall time from start to exit, the same logs for both):

- ``identify whole process, 1 log, warm cache`` -- ``afrjax identify LOG --out P.json
  --no-progress`` with JAX's persistent compilation cache already filled by an earlier run,
  against ``python benchmarks/scipy_identify.py LOG --out P.json`` (numpy closed form +
  ``differential_evolution(vectorized=True, polish=True)`` to convergence). The log: a
  held-out 40-set identification log (seed 101, sensor noise 0.02 A/F, sensor known).
  ``first_call_s`` is afrjax's first run in this benchmark (warm if the cache already held
  the programs from another run, else cold).
- ``identify whole process, N logs in one call, warm cache`` -- the same with N logs
  (``--out DIR``): one process and one compiled call for afrjax, one process and a loop for
  the script; ``afrjax_per_log_s`` and ``peer_per_log_s`` per log.
- ``identify whole process, 1 log, cold cache`` (full runs only) -- afrjax with an empty
  cache folder (every program compiled), against the same script.
- ``estimate whole process, 1 log x 10000 events, warm cache`` -- ``afrjax estimate`` of an
  ``ivct-steps`` log of 10,000 events (quick: 1,000) with the parameters the first identify
  wrote; no peer (the issue's target is 2 s): its default observer (``auto``: known-input)
  is not one a filterpy script runs.
- ``estimate whole process, 1 log x 10000 events, augmented observer`` -- the same log
  estimated with the observer a plain script can run (``observer.model=augmented
  observer.q_step=0``), against ``python benchmarks/filterpy_estimate.py LOG P.json E.csv``
  (numpy reads the log and the parameters, filterpy's ``KalmanFilter`` runs the same
  augmented observer event by event); ``max_abs_diff``: the largest difference of their
  cylinder estimates [A/F].
- ``Python API, fresh process, warm cache`` -- in a new process (the cache filled by the
  jobs above): ``import afrjax``, then the first ``identify_log(log, cfg)`` on the 1-log
  job's log (``afrjax_s``: that call alone; ``import_s`` beside it), and the median of 5
  later calls (``afrjax_later_s``); against ``scipy_identify.identify(log)`` in its own fresh
  process (first call and later calls likewise). float64 on both sides, as the CLI.
- ``Python API, float32 (JAX's default), fresh process`` -- the same with x64 left off: the
  API's own precision unless a user enables x64 (the first process compiles the float32
  programs, so the first call is the best over the processes); the peer as above.

The machine is shared: every time is the minimum over ``repeats`` runs (the median is
recorded beside it as ``afrjax_median_s`` / ``peer_median_s``).

    python -m benchmarks.cli [--quick]
"""
from __future__ import annotations

import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from ._util import record

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "benchmarks" / "scipy_identify.py"
FILTERPY_SCRIPT = ROOT / "benchmarks" / "filterpy_estimate.py"
#: the afrjax settings of the filter the filterpy script runs (its docstring)
FILTERPY_SETTINGS = ("observer.model=augmented", "observer.q_step=0")
AFRJAX = Path(sys.executable).with_name("afrjax")


def _env(cache_dir=None, *, smoke: bool = False) -> dict:
    """The CLI's environment as a user has it (no ``XLA_FLAGS``); ``smoke``: the caller's
    flags kept (the harness check compiles at the test suite's quickest settings)."""
    env = {k: v for k, v in os.environ.items() if smoke or k != "XLA_FLAGS"}
    env["JAX_PLATFORMS"] = "cpu"
    if cache_dir is not None:
        env["AFRJAX_CACHE_DIR"] = str(cache_dir)
    return env


def _wall(cmd, env) -> float:
    t0 = time.perf_counter()
    p = subprocess.run(cmd, env=env, capture_output=True, text=True)
    dt = time.perf_counter() - t0
    if p.returncode != 0:
        raise RuntimeError(f"{' '.join(map(str, cmd))}: exit {p.returncode}: {p.stderr[-1000:]}")
    return dt


def _times(cmd_of, repeats: int, env) -> list[float]:
    out = []
    for i in range(repeats):
        out.append(_wall(cmd_of(i), env))
    return out


def _first_and_times(cmd_of, repeats: int, env, smoke: bool) -> tuple[float, list[float]]:
    """``(first_s, times)``: a first run (``cmd_of("first")``, compiling what the cache
    lacks), then ``repeats`` timed runs; in a smoke run no extra first run, the first timed
    run stands for it."""
    first = None if smoke else _wall(cmd_of("first"), env)
    times = _times(cmd_of, repeats, env)
    return (times[0] if smoke else first), times


def _estimates(path: Path):
    """The ``afr_est_*`` columns of an estimates CSV, shape (n_events, n_cyl)."""
    import numpy as np

    from afrjax.data.csvtable import read_csv_table

    table = read_csv_table(path)
    cols = [i for i, h in enumerate(table.header) if h.startswith("afr_est_")]
    return np.array([[float(cells[i]) for i in cols] for _, cells in table.rows])


def estimate_difference(afrjax_csv: Path, peer_csv: Path) -> float:
    """The largest difference between two estimates CSVs' cylinder estimates [A/F]."""
    import numpy as np

    return float(np.max(np.abs(_estimates(afrjax_csv) - _estimates(peer_csv))))


def make_logs(folder: Path, n: int, seed0: int = 101, env: dict | None = None) -> list[Path]:
    """``n`` held-out identification logs (40 sets, default sensor noise), seeds ``seed0 ...``."""
    paths = []
    for i in range(n):
        path = folder / f"log{seed0 + i}.csv"
        _wall([str(AFRJAX), "simulate", "--out", str(path), f"seed={seed0 + i}"], env or _env())
        paths.append(path)
    return paths


#: one fresh process of the Python API: imports, the first call and later calls (JSON out)
API_SCRIPT = r"""
import json, statistics, sys, time
t0 = time.perf_counter()
if sys.argv[1].startswith("afrjax"):
    import jax
    if sys.argv[1] == "afrjax":  # float64, as the CLI runs; "afrjax-float32": the API's own default
        jax.config.update("jax_enable_x64", True)
    from afrjax import identify_log, load_config
    from afrjax.workflows.logs import load_log_from_config
    cfg = load_config([])
    log = load_log_from_config(sys.argv[2], cfg)
    call = lambda: identify_log(log, cfg)
else:
    sys.path.insert(0, sys.argv[3])
    from scipy_identify import identify
    call = lambda: identify(sys.argv[2])
t1 = time.perf_counter()
call()
t2 = time.perf_counter()
later = []
for _ in range(5):
    s = time.perf_counter(); call(); later.append(time.perf_counter() - s)
print(json.dumps({"import_s": t1 - t0, "first_s": t2 - t1, "later_s": statistics.median(later)}))
"""


def api_times(log: Path, env: dict, repeats: int, side: str) -> list[dict]:
    """``repeats`` fresh processes of :data:`API_SCRIPT`'s ``side``: ``"afrjax"`` (the API in
    float64, as the CLI runs), ``"afrjax-float32"`` (at JAX's default precision, the API's
    own unless a user enables x64) or ``"scipy"`` (the script's ``identify``): their records."""
    def one():
        p = subprocess.run([sys.executable, "-c", API_SCRIPT, side, str(log), str(SCRIPT.parent)],
                           env=env, capture_output=True, text=True)
        if p.returncode != 0:
            raise RuntimeError(f"API job ({side}): exit {p.returncode}: {p.stderr[-1000:]}")
        return json.loads(p.stdout.strip().splitlines()[-1])
    return [one() for _ in range(repeats)]


def run(quick: bool = False) -> list[dict]:
    repeats = 1 if quick == "smoke" else 2 if quick else 5
    n_logs = 2 if quick else 10
    records = []
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        env = _env(smoke=quick == "smoke")  # the user's cache (AFRJAX_CACHE_DIR or ~/.cache/afrjax/xla)
        logs = make_logs(tmp, n_logs, env=env)
        afr = lambda i, ls=logs[:1]: [str(AFRJAX), "identify", *map(str, ls), "--out",
                                      str(tmp / f"a{i}.json" if len(ls) == 1 else tmp / f"a{i}"),
                                      "--no-progress"]
        peer = lambda i, ls=logs[:1]: [sys.executable, str(SCRIPT), *map(str, ls), "--out",
                                       str(tmp / f"s{i}.json" if len(ls) == 1 else tmp / f"s{i}")]
        smoke = quick == "smoke"  # the harness's check: one run of each, its first call is that run
        first, a = _first_and_times(afr, repeats, env, smoke)
        s = _times(peer, repeats, env)
        common = {"log": "40 steady sets x 30 cycles, sensor noise 0.02 A/F, sensor known (K, c)",
                  "peer": "python benchmarks/scipy_identify.py: numpy closed form + scipy "
                          "differential_evolution(vectorized=True, polish=True) to convergence",
                  "repeats": repeats, "timing": "wall time of the whole process, min over repeats"}
        records.append(record("identify whole process, 1 log, warm cache", min(a), min(s),
                              first_call_s=first, afrjax_median_s=statistics.median(a),
                              peer_median_s=statistics.median(s), **common))
        afr_n = lambda i: afr(f"n{i}", logs)
        peer_n = lambda i: peer(f"n{i}", logs)
        first, a = _first_and_times(afr_n, repeats, env, smoke)
        s = _times(peer_n, repeats, env)
        records.append(record(f"identify whole process, {n_logs} logs in one call, warm cache", min(a), min(s),
                              first_call_s=first, afrjax_median_s=statistics.median(a),
                              peer_median_s=statistics.median(s), afrjax_per_log_s=min(a) / n_logs,
                              peer_per_log_s=min(s) / n_logs, n_logs=n_logs, **common))
        best = lambda rs, k: min(r[k] for r in rs)
        # the API as the CLI runs it (float64), then at JAX's default precision (float32:
        # the API's own default, a new user's; its first process compiles the float32
        # programs), against the same peer processes (numpy, one precision)
        n_api = 1 if smoke else 3
        s = api_times(logs[0], env, n_api, "scipy")
        for side, precision, job in (
                ("afrjax", "float64", "Python API, fresh process, warm cache: first identify_log call"),
                ("afrjax-float32", "float32", "Python API, float32 (JAX's default), fresh process: first identify_log call")):
            a = api_times(logs[0], env, n_api, side)
            records.append(record(job,
                                  best(a, "first_s"), best(s, "first_s"), first_call_s=best(a, "first_s"),
                                  afrjax_later_s=best(a, "later_s"),
                                  peer_later_s=best(s, "later_s"), ratio_later=best(s, "later_s") / best(a, "later_s"),
                                  afrjax_later_each_s=[r["later_s"] for r in a], peer_later_each_s=[r["later_s"] for r in s],
                                  afrjax_import_s=best(a, "import_s"), peer_import_s=best(s, "import_s"),
                                  repeats=len(a), precision=precision,
                                  timing="in-process wall time of the call, min over fresh processes",
                                  log=common["log"], peer="benchmarks/scipy_identify.identify (numpy + scipy DE)"))
        # estimate: a 10,000-event ivct-steps log (2,500 cycles; quick: 1,000 events) with the
        # parameters of the first identify, warm cache; the target, no peer script
        n_events = 16 * ((1000 if quick else 10_000) // 16)  # 4 steps of 4 events per cycle
        steps = tmp / "steps.csv"
        _wall([str(AFRJAX), "simulate", "--out", str(steps), "scenario=ivct-steps", "seed=3",
               f"scenarios.ivct_steps.step_cycles={n_events // 16}"], env)
        est = lambda i: [str(AFRJAX), "estimate", str(steps), "--params", str(tmp / "afirst.json"
                                                                                if not smoke else tmp / "a0.json"),
                         "--out", str(tmp / f"e{i}.csv")]
        first, a = _first_and_times(est, repeats, env, smoke)
        records.append(record(f"estimate whole process, 1 log x {n_events} events, warm cache", min(a), None,
                              first_call_s=first, afrjax_median_s=statistics.median(a), repeats=repeats,
                              log=f"ivct-steps, {n_events} events (4 steps), the identified parameters",
                              timing="wall time of the whole process, min over repeats",
                              target_s=2.0 if not quick else None))
        # the same log with the filter a filterpy script can run (augmented, no step variance),
        # against that script; their estimates checked equal
        params = tmp / ("afirst.json" if not smoke else "a0.json")
        est_aug = lambda i: [str(AFRJAX), "estimate", str(steps), "--params", str(params), "--out",
                             str(tmp / f"ea{i}.csv"), *FILTERPY_SETTINGS]
        est_peer = lambda i: [sys.executable, str(FILTERPY_SCRIPT), str(steps), str(params), str(tmp / f"ep{i}.csv")]
        first, a = _first_and_times(est_aug, repeats, env, smoke)
        s = _times(est_peer, repeats, env)
        records.append(record(f"estimate whole process, 1 log x {n_events} events, augmented observer", min(a),
                              min(s), first_call_s=first, afrjax_median_s=statistics.median(a),
                              peer_median_s=statistics.median(s), repeats=repeats,
                              max_abs_diff=estimate_difference(tmp / "ea0.csv", tmp / "ep0.csv"),
                              afrjax_settings=" ".join(FILTERPY_SETTINGS),
                              log=f"ivct-steps, {n_events} events (4 steps), the identified parameters",
                              peer="python benchmarks/filterpy_estimate.py: numpy + filterpy KalmanFilter, "
                                   "the same observer",
                              timing="wall time of the whole process, min over repeats"))
        if not quick:
            cold = [_wall(afr(f"c{i}"), _env(tmp / f"cache{i}")) for i in range(3)]
            s = _times(peer, 3, env)
            records.append(record("identify whole process, 1 log, cold cache", min(cold), min(s),
                                  first_call_s=min(cold), afrjax_median_s=statistics.median(cold),
                                  peer_median_s=statistics.median(s), **{**common, "repeats": 3}))
    return records


def main(argv=None) -> int:
    import argparse

    p = argparse.ArgumentParser(prog="python -m benchmarks.cli", description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true")
    args = p.parse_args(argv)
    for r in run(quick=args.quick):
        print(json.dumps(r))
    return 0


if __name__ == "__main__":
    sys.exit(main())
