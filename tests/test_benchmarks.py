"""The benchmark harness runs at its smallest sizes (--smoke: --quick with fewer repeats and
smaller batches) and writes complete JSON (no timing assertions)."""
import json
import math
import os
import subprocess
import sys
from pathlib import Path

import jax
import pytest
from conftest import TEST_XLA_FLAGS

ROOT = Path(__file__).resolve().parents[1]


def test_quick_harness_writes_complete_json(tmp_path):
    """Every job of every suite runs and records both times (the smallest sizes: the numbers
    are not the point here, the harness is)."""
    out = tmp_path / "bench.json"
    env = {**os.environ, "XLA_FLAGS": TEST_XLA_FLAGS, "MPLBACKEND": "Agg"}
    proc = subprocess.run([sys.executable, "-m", "benchmarks", "--smoke", "--out", str(out)], cwd=ROOT,
                          capture_output=True, text=True, env=env, timeout=600)
    assert proc.returncode == 0, proc.stderr[-2000:]
    records = json.loads(out.read_text())
    for r in records:
        assert {"job", "afrjax_s", "peer_s", "ratio"} <= set(r), r
    jobs = [r["job"] for r in records]
    suites = {r.get("suite") for r in records}
    assert {"engine", "observer", "identify", "scaling"} <= suites
    assert any(j.startswith("engine 64 x") for j in jobs)            # simulate a batch of scenarios
    assert any("logs x" in j and "full filter" in j for j in jobs)    # filter a batch of logs
    assert any(j.startswith("de+polish") for j in jobs)              # identify the 40-set data set
    assert any("data sets, one call" in j for j in jobs)             # many data sets in one call
    multi = next(r for r in records if "multi-rate filter" in r["job"])  # several readings per event
    assert multi["max_abs_diff_vs_peers"] < 1e-9, multi                # equals filterpy's vector updates
    # whole processes: afrjax identify against the plain scipy script, one log and several
    assert {"identify whole process, 1 log, warm cache",
            "identify whole process, 2 logs in one call, warm cache",
            "Python API, fresh process, warm cache: first identify_log call"} <= set(jobs)
    apis = [r for r in records if r["job"].startswith("Python API")]
    assert sorted(r["precision"] for r in apis) == ["float32", "float64"], apis  # as the CLI runs, and the API's default
    for api in apis:
        assert math.isfinite(api["afrjax_later_s"]) and math.isfinite(api["peer_later_s"]), api
    for r in records:
        if r.get("suite") in ("engine", "observer", "identify", "cli"):
            if "target_s" in r and r["peer_s"] is None:  # a job against the target, no peer
                assert all(math.isfinite(r[k]) for k in ("afrjax_s", "first_call_s")) and r["ratio"] is None, r
                continue
            # the ratio is the peer's time over afrjax's, both measured (finite) in this run
            assert all(math.isfinite(r[k]) for k in ("afrjax_s", "peer_s", "first_call_s")), r
            assert r["ratio"] == pytest.approx(r["peer_s"] / r["afrjax_s"], rel=1e-12), r
    assert any(j.startswith("estimate whole process, 1 log x") for j in jobs)
    aug = next(r for r in records if r["job"].startswith("estimate whole process") and "augmented" in r["job"])
    assert aug["max_abs_diff"] < 1e-7, aug  # the filterpy script runs the same observer (its CSV: 10 digits)
    assert {"scaling: population size", "scaling: events per log", "scaling: data sets per call",
            "scaling: devices"} <= set(jobs)
    assert (tmp_path / "scaling.png").stat().st_size > 10_000
    machine = next(r for r in records if r["job"] == "machine")
    assert machine["quick"] is True and machine["smoke"] is True and len(machine["devices"]) == 2
    # refuses to overwrite
    again = subprocess.run([sys.executable, "-m", "benchmarks", "--smoke", "--out", str(out)], cwd=ROOT,
                           capture_output=True, text=True, env=env, timeout=120)
    assert again.returncode == 2 and "exists" in again.stderr


def test_the_identify_benchmark_searches_with_the_problem_identify_data_uses(monkeypatch):
    """The DE the identify benchmark times is the library's own on the same data: the
    problem :func:`identify_data` picks (through the data's spec: the normal form where
    every set's pulses carry one fuel, as on the default log mixed by mass). Until
    2026-12-22 the benchmark took the config's spec as it stood and timed the exact per-set
    residuals instead."""
    import importlib
    from dataclasses import replace

    from afrjax.config import load_config
    from afrjax.identify import identify_data
    from afrjax.workflows.scenarios import simulate_log
    from benchmarks.identify import DE, AfrjaxSearch

    pipeline = importlib.import_module("afrjax.identify.pipeline")
    log = simulate_log(load_config(["scenarios.identification.n_sets=6"]))
    key = jax.random.PRNGKey(0)
    search = AfrjaxSearch(load_config(DE), [log], key)
    used, problem = [], pipeline.problem
    monkeypatch.setattr(pipeline, "problem", lambda *a: used.append(problem(*a)) or used[-1])
    st = search.settings
    identify_data(search.spaces, search.datas, replace(st, de=replace(st.de, generations=2), polish=False), key)
    assert len(used) == 1 and search.problem is used[0]
    assert search.problem.prepare is not None  # the normal form
