"""The ``afrjax`` command line: simulate, refusal to overwrite, one-line user errors."""
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from afrjax.cli import main
from afrjax.data.eventlog import read_event_log

from _reference import np_simulate


@pytest.fixture(scope="module")
def zoh_log(tmp_path_factory):
    out = tmp_path_factory.mktemp("sim") / "x.csv"
    rc = main(["simulate", "--out", str(out), "plant=event", "scenario=identification",
               "sensor.discretisation=zoh", "sensor.noise_std=0", "scenarios.identification.n_sets=6"])
    assert rc == 0
    return out


def test_simulated_log_reproduces_from_its_own_columns(zoh_log):
    log = read_event_log(zoh_log)
    meta = log.meta
    K = [float(v) for v in meta["K"].split()]
    c = [float(v) for v in meta["c"].split()]
    delay_events = float(meta["delay_s"]) / (120.0 / (1600.0 * 4)) - log.phase_deg()[0] / 180.0
    assert np.all(log.phase_deg() == log.phase_deg()[0])
    _, _, y = np_simulate(K, c, float(meta["time_constant_s"]), delay_events,
                          (-0.0000209, 0.00444, 0.31, 7.0848), 1600.0, log.cylinder - 1,
                          log.ivo_duration_deg, log.fuel_mg, log.speed_rpm, meta["discretisation"])
    np.testing.assert_allclose(log.afr_sensor, y, rtol=0, atol=1e-10)
    assert log.set is not None and len(np.unique(log.set)) == 6
    assert log.ivo_duration_deg.min() >= 205 and log.ivo_duration_deg.max() <= 235
    # durations are constant within a set, per cylinder
    for s in range(6):
        sel = log.set == s
        for cyl in range(1, 5):
            assert np.ptp(log.ivo_duration_deg[sel & (log.cylinder == cyl)]) == 0


def test_refuses_to_overwrite_and_force(zoh_log, tmp_path, capsys):
    log = tmp_path / "x.csv"  # a copy: the module's log is shared with tests that may run later
    log.write_bytes(zoh_log.read_bytes())
    before = log.read_bytes()
    assert main(["simulate", "--out", str(log), "sensor.noise_std=0"]) == 2
    assert "exists; pass --force" in capsys.readouterr().err
    assert log.read_bytes() == before
    assert main(["simulate", "--out", str(log), "--force", "scenario=sensor-step"]) == 0
    assert read_event_log(log).meta["scenario"] == "sensor-step"


@pytest.mark.parametrize("scenario", ["ivct-steps", "sensor-step", "speed-sweep"])
def test_every_scenario_simulates(tmp_path, scenario):
    out = tmp_path / "s.csv"
    assert main(["simulate", "--out", str(out), f"scenario={scenario}", "seed=3"]) == 0
    log = read_event_log(out)
    assert log.afr_cylinder is not None and np.isfinite(log.afr_sensor).all()
    if scenario == "ivct-steps":
        assert np.ptp(log.fuel_mg) == 0 and np.ptp(log.speed_rpm) == 0
        assert len(np.unique(log.ivo_duration_deg)) > 4
    if scenario == "sensor-step":
        assert np.ptp(log.ivo_duration_deg) == 0 and len(np.unique(log.fuel_mg)) == 2
    if scenario == "speed-sweep":
        assert len(np.unique(log.speed_rpm)) == 4


def test_seed_changes_the_sets_and_reproduces(tmp_path):
    paths = []
    for i, seed in enumerate([1, 1, 2]):
        out = tmp_path / f"{i}.csv"
        assert main(["simulate", "--out", str(out), f"seed={seed}", "scenarios.identification.n_sets=6"]) == 0
        paths.append(out)
    a, b, c = (read_event_log(p) for p in paths)
    np.testing.assert_array_equal(a.afr_sensor, b.afr_sensor)
    assert not np.array_equal(a.ivo_duration_deg, c.ivo_duration_deg)


@pytest.mark.parametrize("args, pattern", [
    (["simulate", "--out", "{tmp}/a.csv", "sensor.nope=1"], "Key 'nope' not in 'SensorConfig'"),
    (["simulate", "--out", "{tmp}/a.csv", "sensor.time_constant_s=-1"], "must be positive"),
    (["simulate", "--out", "{tmp}/missing/a.csv"], "does not exist"),
])
def test_user_errors_are_one_line(tmp_path, capsys, args, pattern):
    args = [a.replace("{tmp}", str(tmp_path)) for a in args]
    assert main(args) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("afrjax: error:") and pattern in err and "\n" not in err
    assert not (tmp_path / "a.csv").exists()


def test_console_script_exit_code_and_no_traceback(tmp_path):
    exe = Path(sys.executable).with_name("afrjax")
    assert exe.exists()
    env = {**os.environ, "JAX_PLATFORMS": "cpu"}
    ok = subprocess.run([str(exe), "--help"], capture_output=True, text=True, env=env)
    assert ok.returncode == 0 and "simulate" in ok.stdout
    bad = subprocess.run([str(exe), "simulate", "--out", str(tmp_path / "x.csv"), "engine.K=[1]"],
                         capture_output=True, text=True, env=env)
    assert bad.returncode == 2 and "Traceback" not in bad.stderr
    assert bad.stderr.strip().count("\n") == 0 and "engine.K" in bad.stderr
    nocmd = subprocess.run([str(exe), "frobnicate"], capture_output=True, text=True, env=env)
    assert nocmd.returncode == 2 and "Traceback" not in nocmd.stderr


def test_public_api_resolves_every_name():
    import afrjax

    import importlib

    for name in afrjax.__all__:
        # the lazy name is the object its module defines, and the name is documented
        assert getattr(afrjax, name) is getattr(importlib.import_module(afrjax._LAZY[name]), name), name
        assert name in dir(afrjax)


_NO_JAX_FOR = r"""
import sys
from afrjax.cli import main

rc = main(sys.argv[1:])
heavy = sorted({m.split(".")[0] for m in sys.modules} & {"jax", "jaxlib", "numpy", "omegaconf", "evosax"})
print("HEAVY", ",".join(heavy))
sys.exit(rc)
"""


@pytest.mark.parametrize("flag", [["--version"], ["--help"], ["identify", "--help"], ["estimate", "--help"]])
def test_version_and_help_import_neither_jax_nor_numpy(flag):
    """``--version`` prints the installed package's version; it and every ``--help`` stay
    instant: no JAX (nor numpy, omegaconf, evosax) is imported for them."""
    from importlib.metadata import version

    p = subprocess.run([sys.executable, "-c", _NO_JAX_FOR, *flag], capture_output=True, text=True,
                       env={**os.environ, "JAX_PLATFORMS": "cpu"}, timeout=60)
    assert p.returncode == 0, p.stderr
    assert p.stdout.strip().splitlines()[-1] == "HEAVY", p.stdout
    if flag == ["--version"]:
        assert p.stdout.splitlines()[0] == f"afrjax {version('afrjax')}"
    exe = Path(sys.executable).with_name("afrjax")
    q = subprocess.run([str(exe), *flag], capture_output=True, text=True, timeout=60)
    assert q.returncode == 0 and q.stdout.strip() and "Traceback" not in q.stderr


_COMPILE_ONE = r"""
import sys
if sys.argv[1] == "jax-first":
    import jax
    jax.config.update("jax_compilation_cache_dir", sys.argv[2])
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
import afrjax
import jax, jax.numpy as jnp
print("DIR", jax.config.jax_compilation_cache_dir)
jax.jit(lambda x: jnp.sin(x) * 3.0 + x)(jnp.arange(5.0)).block_until_ready()
"""


@pytest.mark.parametrize("case", ["default", "off", "jax-first"])
def test_the_python_api_uses_the_persistent_cache_unless_told_not_to(tmp_path, case):
    """``import afrjax`` turns JAX's persistent compilation cache on (the folder
    ``AFRJAX_CACHE_DIR`` gets the compiled program); ``AFRJAX_CACHE=0`` keeps it off; a
    cache folder the user set before is left alone."""
    cache, own = tmp_path / "cache", tmp_path / "own"
    env = {k: v for k, v in os.environ.items() if not k.startswith("JAX_") and not k.startswith("AFRJAX_")}
    env.update(JAX_PLATFORMS="cpu", AFRJAX_CACHE_DIR=str(cache), **({"AFRJAX_CACHE": "0"} if case == "off" else {}))
    p = subprocess.run([sys.executable, "-c", _COMPILE_ONE, case, str(own)], capture_output=True,
                       text=True, env=env, timeout=120)
    assert p.returncode == 0, p.stderr
    files = lambda d: [q for q in d.rglob("*") if q.is_file()] if d.exists() else []
    if case == "default":
        assert p.stdout.split() == ["DIR", str(cache)] and files(cache)
    if case == "off":
        assert p.stdout.split() == ["DIR", "None"] and not files(cache)
    if case == "jax-first":
        assert p.stdout.split() == ["DIR", str(own)] and files(own) and not files(cache)
