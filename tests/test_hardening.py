"""Hostile but realistic use: inputs never destroyed, Ctrl-C and every bad argument in one
line, sizes that cannot fit refused up front, and faulty sensor data warned about."""
import json
import os
import signal
import subprocess
import sys
import time
import warnings
from dataclasses import fields
from pathlib import Path

import numpy as np
import pytest

from afrjax.cli import main
from afrjax.config import load_config, sensor_delay_s
from afrjax.data.eventlog import read_event_log, write_event_log
from afrjax.workflows.scenarios import simulate_log
from afrjax.errors import AfrjaxError, AfrjaxWarning
from afrjax.paramsfile import IdentifiedParams, read_params, write_params
from afrjax.workflows.models import observer_settings_from_config

EXE = Path(sys.executable).with_name("afrjax")
ENV = {**os.environ, "JAX_PLATFORMS": "cpu"}
SMALL = ["scenario=ivct-steps", "scenarios.ivct_steps.step_cycles=12"]


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    """A small ivct-steps log, its true parameters, and a time-based CSV measurement."""
    d = tmp_path_factory.mktemp("inputs")
    cfg = load_config(SMALL)
    log = simulate_log(cfg)
    write_event_log(log, d / "log.csv")
    write_params(d / "p.json", IdentifiedParams(np.asarray(cfg.mixing.c), np.asarray(cfg.engine.K),
                                                cfg.sensor.time_constant_s, 2.0, "zoh",
                                                delay_s=sensor_delay_s(cfg)))
    from _measurement import retime, write_timed_csv

    write_timed_csv(retime(log)[0], d / "bench.csv")
    return d, cfg, log


def _one_line(capsys, pattern):
    err = capsys.readouterr().err.strip()
    assert err.startswith("afrjax: error:") and "\n" not in err and "Traceback" not in err, err
    assert pattern in err, err
    return err


# --- 1-3: data loss -------------------------------------------------------------------

@pytest.mark.parametrize("force", [[], ["--force"]])
def test_an_output_that_is_an_input_is_refused(files, capsys, force):
    d, _, _ = files
    (d / "sub").mkdir(exist_ok=True)
    link = d / "link.csv"
    if not link.exists():
        link.symlink_to(d / "log.csv")
    before = {p: (d / p).read_bytes() for p in ("log.csv", "p.json", "bench.csv")}
    cases = [
        ["estimate", str(d / "log.csv"), "--params", str(d / "p.json"), "--out", str(d / "log.csv")],
        ["estimate", str(d / "log.csv"), "--params", str(d / "p.json"), "--out", str(d / "sub/../p.json")],
        ["estimate", str(link), "--params", str(d / "p.json"), "--out", str(d / "log.csv")],
        ["estimate", str(d / "log.csv"), "--params", str(d / "p.json"), "--out", str(link)],
        ["identify", str(d / "log.csv"), "--out", str(d / "sub/../log.csv")],
        ["identify", str(d / "log.csv"), "--sensor", str(d / "p.json"), "--out", str(d / "p.json")],
        ["import", str(d / "bench.csv"), "--out", str(d / "bench.csv"), "channels.crank_angle=crank"],
    ]
    for args in cases:
        assert main([*args, *force]) == 2, args
        _one_line(capsys, "is the input")
    assert {p: (d / p).read_bytes() for p in before} == before


def _unwritable_dir(tmp_path) -> Path:
    if os.geteuid() != 0:
        ro = tmp_path / "ro"
        ro.mkdir()
        ro.chmod(0o555)
        return ro
    if not Path("/sys").is_dir():
        pytest.skip("no read-only folder for root")
    return Path("/sys")  # root writes anywhere but on a read-only file system


def test_an_unwritable_folder_fails_in_one_line_before_the_work(files, tmp_path, capsys):
    d, _, _ = files
    ro = _unwritable_dir(tmp_path)
    # a job that would take minutes: refused before it starts
    assert main(["simulate", "--out", str(ro / "x.csv"), "scenarios.identification.n_sets=20000"]) == 2
    _one_line(capsys, "cannot write")
    assert main(["estimate", str(d / "log.csv"), "--params", str(d / "p.json"), "--out", str(ro / "e.csv")]) == 2
    _one_line(capsys, "cannot write")
    assert main(["demo", "--out", str(ro / "demo")]) == 2
    _one_line(capsys, "cannot create the run folder")


@pytest.mark.parametrize("umask, mode", [(0o022, 0o644), (0o027, 0o640), (0o002, 0o664)])
def test_written_files_follow_the_umask(files, tmp_path, umask, mode):
    d, _, _ = files
    old = os.umask(umask)
    try:
        assert main(["simulate", "--out", str(tmp_path / "s.csv"), *SMALL]) == 0
        assert main(["simulate", "--out", str(tmp_path / "s.csv"), "--force", *SMALL]) == 0  # replaced
        assert main(["estimate", str(d / "log.csv"), "--params", str(d / "p.json"),
                     "--out", str(tmp_path / "e.csv")]) == 0
    finally:
        os.umask(old)
    for name in ("s.csv", "e.csv"):
        assert (tmp_path / name).stat().st_mode & 0o777 == mode, name
    assert sorted(p.name for p in tmp_path.iterdir()) == ["e.csv", "s.csv"]  # no temporary left


# --- 4: Ctrl-C --------------------------------------------------------------------------

def _interrupt(args, delay_s, cwd):
    proc = subprocess.Popen([str(EXE), *args], cwd=cwd, env=ENV, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    # from the moment the command's watcher thread runs (before that is the interpreter's own
    # start-up, where afrjax's code has not run yet; on a loaded machine that takes a while)
    tasks = Path(f"/proc/{proc.pid}/task")
    t0 = time.monotonic()
    while tasks.is_dir() and len(list(tasks.iterdir())) < 2 and proc.poll() is None and time.monotonic() - t0 < 30:
        time.sleep(0.01)
    time.sleep(delay_s)
    proc.send_signal(signal.SIGINT)
    try:
        out, err = proc.communicate(timeout=60)
    except subprocess.TimeoutExpired:
        proc.kill()
        out, err = proc.communicate()
        pytest.fail(f"{args[0]}: still running 60 s after SIGINT (swallowed?): {err[-500:]}")
    return proc.returncode, out, err


@pytest.mark.parametrize("command", ["simulate", "identify", "import", "demo", "identify-many"])
def test_ctrl_c_is_one_line_exit_130_and_leaves_nothing(files, tmp_path, command):
    d, _, _ = files
    args = {
        "identify-many": ["identify", str(d / "log.csv"), str(d / "bench.csv"), "--out", "out",
                          "identify.generations=100000", "identify.chunk_generations=20", "identify.early_stop_rtol=0",
                          "channels.crank_angle=crank"],
        "simulate": ["simulate", "--out", "out.csv", "plant=engine", "scenarios.identification.n_sets=400"],
        "identify": ["identify", str(d / "log.csv"), "--out", "out.json", "identify.generations=100000", "identify.early_stop_rtol=0",
                     "identify.chunk_generations=20"],
        "import": ["import", str(d / "bench.csv"), "--out", "out.csv", "channels.crank_angle=crank"],
        "demo": ["demo", "--out", "out"],
    }[command]
    n130 = 0
    # from start-up (imports) through JAX compilation to the work and its progress bar
    for delay in ((0.0, 0.2, 0.4, 0.7, 1.0) if command == "import" else (0.0, 1.2, 2.7, 5.7)):
        cwd = tmp_path / f"at{delay}"
        cwd.mkdir()
        rc, _, err = _interrupt(args, delay, cwd)
        assert "Traceback" not in err, err[-2000:]
        if rc in (0, 2) and command == "identify-many":  # finished: the folder, complete
            assert (cwd / "out" / "log.json").exists()
            continue
        if rc == 0:  # finished before the signal: complete output
            assert (cwd / args[args.index("--out") + 1]).exists()
            continue
        n130 += 1
        assert rc == 130, (delay, rc, err[-2000:])
        assert err.rstrip().splitlines()[-1] == "afrjax: interrupted"
        assert sum("afrjax:" in line for line in err.splitlines()) == 1, err
        assert list(cwd.iterdir()) == [], (delay, list(cwd.iterdir()))  # no partial output
    assert n130 >= 2


_WRITER_RACING_THE_INTERRUPT = r"""
import os, signal, sys
from pathlib import Path
from afrjax import io
from afrjax.cli import signals

d = Path(sys.argv[1])
d.mkdir()
with signals.interrupts_end_the_process():
    io.register_partial(d)
    os.kill(os.getpid(), signal.SIGINT)
    try:
        while True:  # writes into the run folder until the interrupt has removed it
            (d / "config.yaml").write_text("x")
    except OSError as exc:
        signals.yield_to_interrupt()  # what afrjax.cli does before it reports a failure
        print(f"afrjax: error: {exc}", file=sys.stderr)
        sys.exit(2)
"""


def test_an_error_caused_by_the_interrupts_cleanup_prints_nothing_more():
    """The interrupt removes the run folder while the command still writes into it: the
    command's resulting error must not print a second line (seen in CI on ``demo``)."""
    import tempfile

    with tempfile.TemporaryDirectory() as tmp:
        for _ in range(3):
            run_dir = Path(tmp) / f"out{_}"
            p = subprocess.run([sys.executable, "-c", _WRITER_RACING_THE_INTERRUPT, str(run_dir)],
                               capture_output=True, text=True, timeout=60)
            assert p.returncode == 130, p.stderr
            assert p.stderr.strip().splitlines() == ["afrjax: interrupted"], p.stderr
            assert not run_dir.exists()


def test_an_interrupted_command_in_process_leaves_no_partial_output(tmp_path, monkeypatch):
    """Without the signal (e.g. in a thread): KeyboardInterrupt mid-run, exit 130, run folder gone."""
    from afrjax.workflows import reproduce

    def boom(*a, **k):
        raise KeyboardInterrupt

    monkeypatch.setattr(reproduce, "reproduce", boom)
    assert main(["demo", "--out", str(tmp_path / "demo")]) == 130
    assert not (tmp_path / "demo").exists()


def test_an_interrupt_after_the_file_is_in_place_but_before_the_command_ends_removes_it(
        tmp_path, monkeypatch, capsys):
    """The window the subprocess test hit in CI (``import`` at 1 s, exit 130 with its CSV in
    place): the command wrote its file and was still printing its summary. A new file stays
    partial until the command ends; a file replaced with --force and a file written outside
    a command (the Python API) are left alone."""
    from afrjax import io
    from afrjax.cli import simulate

    def boom(*a, **k):
        raise KeyboardInterrupt

    monkeypatch.setattr(simulate, "summary", boom)  # after write_event_log, before the end
    out = tmp_path / "x.csv"
    over = ["plant=event", "scenarios.identification.n_sets=2"]
    assert main(["simulate", "--out", str(out), *over]) == 130
    assert not out.exists()
    monkeypatch.undo()
    assert main(["simulate", "--out", str(out), *over]) == 0 and out.exists()  # complete, kept
    before = out.read_bytes()
    monkeypatch.setattr(simulate, "summary", boom)
    assert main(["simulate", "--out", str(out), "--force", *over, "seed=3"]) == 130
    assert out.exists() and out.read_bytes() != before  # replaced on request: not removed
    api = tmp_path / "api.txt"
    io.atomic_write_text(api, "x")  # outside a command
    io.remove_partial()
    assert api.exists()


def test_an_interrupt_racing_the_rename_leaves_the_file_complete_and_removed_or_never_placed(tmp_path, monkeypatch):
    """The window the subprocess test hit on 2026-12-21 (``import`` at 0.7 s: exit 130 with
    its CSV in place): the watcher thread removed the outputs between the rename and the
    file's registration as partial. The rename and the registration are now one step under
    the lock: an interrupt during the rename removes the file once it is in place; one that
    ended the command before the rename keeps it from being put in place; one after the
    command finished ends nothing and leaves its output."""
    import threading

    from afrjax import io

    real_replace = io.os.replace
    watcher = []

    def replace_while_interrupted(src, dst):  # the watcher takes over during the rename
        t = threading.Thread(target=lambda: io.interrupt_command() and io.remove_partial())
        t.start()
        t.join(0.2)  # it waits for the lock the writer holds
        assert t.is_alive()
        watcher.append(t)
        real_replace(src, dst)

    io.begin_command()
    monkeypatch.setattr(io.os, "replace", replace_while_interrupted)
    during = tmp_path / "during.csv"
    io.atomic_write_text(during, "x")
    watcher[0].join(5)
    assert not during.exists() and list(tmp_path.iterdir()) == []
    monkeypatch.setattr(io.os, "replace", real_replace)

    io.begin_command()
    assert io.interrupt_command()  # the interrupt came first
    io.remove_partial()
    with pytest.raises(AfrjaxError, match="not written"):
        io.atomic_write_text(tmp_path / "after.csv", "x")
    assert list(tmp_path.iterdir()) == []
    io.end_command()  # what afrjax.cli does once it has reported the failure

    io.begin_command()
    done = io.atomic_write_text(tmp_path / "done.csv", "x")
    io.commit_partial()
    assert not io.interrupt_command()  # finished: nothing to end
    assert done.read_text() == "x"
    api = io.atomic_write_text(tmp_path / "api.csv", "y")  # outside a command: written
    assert api.exists()


# --- 5-8: overrides and numbers ---------------------------------------------------------

@pytest.mark.parametrize("args, pattern", [
    (["sensor.noise_std=${nonexistent}"], "interpolations"),
    (["seed=${oc.env:HOME}"], "interpolations"),
    (["engine.name=${oc.env:HOME}"], "interpolations"),
    (["seed=1180591620717411303424"], "seed must lie in"),
    (["scenarios.identification.n_sets=99999999999"], "scenarios.identification.n_sets"),
    (["sensor.noise_std:0"], "'sensor.noise_std:0' is neither an option nor a key=value"),
    (["=5"], "'=5' is neither"),
    (["bareword"], "'bareword' is neither"),
    (["scenarios.identification.n_sets=100000000"], "scenarios.identification.n_sets=100000000 needs"),
    (["identify.population_size=1000000000"], "identify.population_size=1000000000 needs"),
])
def test_bad_overrides_are_one_line(tmp_path, capsys, args, pattern):
    t0 = time.perf_counter()
    assert main(["simulate", "--out", str(tmp_path / "x.csv"), *args]) == 2
    _one_line(capsys, pattern)
    assert not (tmp_path / "x.csv").exists()
    assert time.perf_counter() - t0 < 60  # refused up front, not after the work


def test_a_malformed_override_after_an_input_is_an_error(files, tmp_path, capsys):
    d, _, _ = files
    assert main(["estimate", str(d / "log.csv"), "sensor.noise_std:0", "--params", str(d / "p.json"),
                 "--out", str(tmp_path / "e.csv")]) == 2
    _one_line(capsys, "neither an option nor a key=value")


def test_memory_estimate_names_the_key_and_passes_every_default(files):
    from afrjax.config import check_memory, memory_needs

    _, cfg, log = files
    needs = memory_needs(cfg)
    assert max(needs.values()) < 2 ** 30  # the defaults need far less than 1 GiB
    # a lower estimate: at least the log's own columns
    columns = sum(np.asarray(getattr(log, f.name)).nbytes for f in fields(log)
                  if isinstance(getattr(log, f.name), np.ndarray))
    assert columns <= needs["scenarios.ivct_steps.step_cycles"]
    big = max(needs, key=needs.get)
    with pytest.raises(AfrjaxError, match=rf"{big}=\S+ needs at least"):
        check_memory(cfg, available_bytes=needs[big] * 0.99)
    check_memory(cfg, available_bytes=needs[big] * 1.01)


# --- the config's table: one rule per field, next to it ---------------------------------

def test_every_bound_of_the_table_is_enforced_with_a_one_line_error():
    """For every field with a numeric bound: the bound itself passes or fails as its
    open/closed side says, a value just across it fails naming the key."""
    from afrjax.config import RULES, bound_value, get_key

    base = load_config([])
    checked = 0
    for key, (tp, rule) in RULES.items():
        if rule is None or tp not in (int, float):
            continue
        value = get_key(base, key)
        is_list = not isinstance(value, (int, float)) and value is not None
        for side, op in (("gt", "open"), ("ge", "closed"), ("lt", "open"), ("le", "closed")):
            b = getattr(rule, side)
            if b is None:
                continue
            b = bound_value(b, base)[0]
            step = 1 if tp is int else max(abs(b) * 1e-6, 1e-9)
            outside = b - step if side in ("gt", "ge") else b + step
            if side == "gt" and tp is int:
                outside = b
            if side == "lt" and tp is int:
                outside = b
            v = tp(outside)
            new = (f"[{', '.join([repr(v)] * len(value))}]" if is_list else repr(v))
            with pytest.raises(AfrjaxError, match=key.replace(".", r"\.")) as exc:
                load_config([f"{key}={new}"])
            assert "\n" not in str(exc.value)
            checked += 1
    assert checked >= 60


def test_config_does_not_import_the_plant_and_de_defaults_are_the_configs():
    code = "import sys, afrjax.config; print(any(m.startswith('afrjax.plant') for m in sys.modules))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=ENV)
    assert out.stdout.strip() == "False", out.stderr
    from afrjax.config import IdentifyConfig
    from afrjax.identify.evolution import DESettings

    de, idc = DESettings(), IdentifyConfig()
    for f in fields(DESettings):
        assert getattr(de, f.name) == getattr(idc, "de_sampler" if f.name == "sampler" else f.name)
    with pytest.raises(AfrjaxError, match="identify.crossover_rate"):
        DESettings(crossover_rate=1.5).check()
    with pytest.raises(AfrjaxError, match="identify.objective must be one of auto, steady, simulate"):
        load_config(["identify.objective=observer"])


# --- 9-11: files --------------------------------------------------------------------------

def test_too_few_valid_sensor_samples_is_an_error(files, tmp_path, capsys):
    d, _, log = files
    nan = log.with_sensor(np.full(log.n_events, np.nan))
    write_event_log(nan, tmp_path / "nan.csv")
    write_event_log(log.slice(0, 4), tmp_path / "short.csv")
    for name in ("nan.csv", "short.csv"):
        assert main(["estimate", str(tmp_path / name), "--params", str(d / "p.json"),
                     "--out", str(tmp_path / "e.csv")]) == 2
        _one_line(capsys, "valid sensor samples")
    assert not (tmp_path / "e.csv").exists()


def test_a_long_sensor_gap_is_named_in_a_warning(files, paper_cfg):
    from afrjax.observer import estimate_log

    d, cfg, log = files
    y = np.array(log.afr_sensor)
    y[100:140] = np.nan
    with pytest.warns(AfrjaxWarning, match=r"events 100\.\.139.*prediction"):
        estimate_log(log.with_sensor(y), read_params(d / "p.json"), observer_settings_from_config(cfg))


def test_params_files_get_the_configs_ranges(files, tmp_path, capsys):
    d, _, _ = files
    obj = json.loads((d / "p.json").read_text())
    v1 = {k: v for k, v in obj.items() if k not in ("delay_s", "format_version")}  # a version-1 file
    for key, value, pattern in (("delay_s", -0.01, "'delay_s' must be non-negative"),
                                ("time_constant_s", 0.0, "'time_constant_s' must be positive"),
                                ("K", [0.6, 0, 0, 0], "'K' entries must lie in (-0.5, 0.5)"),
                                ("c", [1.5, -0.5], "'c' entries must be non-negative")):
        (tmp_path / "bad.json").write_text(json.dumps({**obj, key: value}))
        assert main(["estimate", str(d / "log.csv"), "--params", str(tmp_path / "bad.json"),
                     "--out", str(tmp_path / "e.csv")]) == 2
        _one_line(capsys, pattern)
    (tmp_path / "bad.json").write_text(json.dumps({**v1, "delay_events": 1e6}))
    assert main(["estimate", str(d / "log.csv"), "--params", str(tmp_path / "bad.json"),
                 "--out", str(tmp_path / "e.csv")]) == 2
    _one_line(capsys, "'delay_events' must lie in [0, sensor.max_delay_events=12]")
    # the bound follows the run's config
    (tmp_path / "d13.json").write_text(json.dumps({**v1, "delay_events": 13.0}))
    with pytest.raises(AfrjaxError, match="max_delay_events=12"):
        read_params(tmp_path / "d13.json")
    assert read_params(tmp_path / "d13.json", max_delay_events=16).delay_events == 13


def test_a_utf8_bom_is_accepted(files, tmp_path):
    d, cfg, log = files
    for name in ("log.csv", "p.json", "bench.csv"):
        (tmp_path / name).write_bytes(b"\xef\xbb\xbf" + (d / name).read_bytes())
    got = read_event_log(tmp_path / "log.csv")
    np.testing.assert_array_equal(got.afr_sensor, log.afr_sensor)
    assert read_params(tmp_path / "p.json").delay_s == sensor_delay_s(cfg)
    assert main(["import", str(tmp_path / "bench.csv"), "--out", str(tmp_path / "i.csv"),
                 "channels.crank_angle=crank"]) == 0
    assert main(["estimate", str(tmp_path / "log.csv"), "--params", str(tmp_path / "p.json"),
                 "--out", str(tmp_path / "e.csv")]) == 0


# --- 12-13: faulty sensors ----------------------------------------------------------------

def _estimate_warnings(log, params, *overrides):
    from afrjax.observer import estimate_log, estimation_errors

    o = observer_settings_from_config(load_config(list(overrides)))
    with warnings.catch_warnings(record=True) as rec:
        warnings.simplefilter("always", AfrjaxWarning)
        est = estimate_log(log, params, o)
    e = estimation_errors(est.afr_est, est.afr_cylinder_est, log)
    return [str(w.message) for w in rec if issubclass(w.category, AfrjaxWarning)], e


def test_spikes_are_gated_by_default_or_warned_about(files):
    d, _, log = files
    params = read_params(d / "p.json")
    y = np.array(log.afr_sensor)
    idx = np.random.default_rng(0).choice(log.n_events, size=log.n_events // 100, replace=False)
    y[idx] *= 1.5
    spiky = log.with_sensor(y)
    clean_w, clean = _estimate_warnings(log, params)
    assert not clean_w, clean_w
    spiky_w, spiky_e = _estimate_warnings(spiky, params)
    if load_config([]).observer.gate_chi2 > 0:  # gated by default: the spikes cost little
        assert spiky_e.steady_max < clean.steady_max + 0.01
    else:
        assert any("beyond 4 sigma" in w for w in spiky_w), spiky_w
    off_w, off = _estimate_warnings(spiky, params, "observer.gate_chi2=0")
    assert any("beyond 4 sigma" in w and "gate_chi2=16" in w for w in off_w), off_w
    assert off.steady_max > 0.05  # what the gate prevents


def test_a_sensor_offset_is_warned_about(files):
    d, _, log = files
    params = read_params(d / "p.json")
    w, _ = _estimate_warnings(log.with_sensor(log.afr_sensor + 0.3), params)
    assert any("mean A/F is +2" in m and "offset" in m for m in w), w
    w, _ = _estimate_warnings(log, params)
    assert not any("mean A/F" in m for m in w), w


def test_the_mean_af_check_mixes_the_cylinders_by_mass_as_the_sensor_does():
    """On the charge path the cylinders' fuel differs, and the sensor's mean is the air over
    the fuel of each cycle, not the mean of the cylinders' A/F (it was: a false 'sensor offset' warning on
    the reference engine's 2800 rpm / 230 deg logs, 1.2 % off). The event plant mixing by
    mass, noise-free, with its true parameters: the check's model mean is the mean over the cycles
    of each cycle's summed air (air_mg (1 + K)) over its fuel (a numpy loop, independent) and
    agrees with the sensor's mean; a 2 % offset is still warned about."""
    from afrjax.observer.estimate import MEAN_AFR_TOLERANCE, model_mean_afr, warn_mean_afr
    from afrjax.workflows.scenarios import true_params

    cfg = load_config(["plant=event", "engine.air_path=charge", "scenario=ivct-steps", "sensor.noise_std=0",
                       "scenarios.ivct_steps.step_cycles=40"])
    log = simulate_log(cfg)
    # the charge path's K is relative to the ECU's charge (the log's meta); true_params gives the engine's own
    K_log = np.array([float(x) for x in log.meta["K"].split()])
    ep = true_params(cfg)._replace(K=np.asarray(K_log))
    K = K_log[np.asarray(log.cylinder) - 1]
    air, fuel = np.asarray(log.air_mg, float) * (1.0 + K), np.asarray(log.fuel_mg, float)
    assert np.ptp(fuel) / np.mean(fuel) > 0.05  # the cylinders' fuel differs
    n = len(fuel) // 4 * 4  # whole cycles of the 4 cylinders: the air over the fuel per cycle, then the mean
    by_mass = np.mean([air[k:k + 4].sum() / fuel[k:k + 4].sum() for k in range(0, n, 4)])
    plain = np.mean(air / fuel)
    assert model_mean_afr(log, ep) == pytest.approx(by_mass, rel=1e-9)
    assert abs(np.mean(log.afr_sensor) / by_mass - 1.0) < 1e-3
    assert abs(np.mean(log.afr_sensor) / plain - 1.0) > 5e-3  # what the plain mean missed

    def caught(lg):
        with warnings.catch_warnings(record=True) as w:
            warnings.simplefilter("always")
            warn_mean_afr(lg, ep)
        return [str(x.message) for x in w if "mean A/F" in str(x.message)]

    assert caught(log) == []
    off = caught(log.with_sensor(log.afr_sensor * (1.0 + 2 * MEAN_AFR_TOLERANCE)))
    assert len(off) == 1 and "mean A/F is +2" in off[0]


# --- 15: long lists ------------------------------------------------------------------------

def test_long_settling_lists_are_summarised():
    from afrjax.cli.estimate import settling_text

    short = settling_text([1.0, 2.0, np.nan])
    assert short == "1, 2, never"
    cycles = np.r_[np.arange(2499) % 7 + 1.0, np.nan]
    text = settling_text(cycles)
    assert len(text) < 80 and "1 .. 7" in text and "median 4" in text and "1 of 2500 never" in text


# --- several logs per call ----------------------------------------------------------------

def test_several_logs_keep_every_guarantee_of_one(files, tmp_path, capsys):
    """``estimate``/``identify`` with several logs or a folder: no output may be an input
    (also through ``..``), no existing file replaced without ``--force``, a file as the
    folder, two logs of one name: each one line, exit 2, before any work; per log the
    same file as the one-log form; a bad log is one line and skipped."""
    d, _, _ = files
    logs = tmp_path / "logs"
    logs.mkdir()
    for name in ("a.csv", "b.csv"):
        (logs / name).write_bytes((d / "log.csv").read_bytes())
    (logs / "c.csv").write_text("# afrjax: event log\nevent,cylinder,afr_sensor\n")
    before = {p: p.read_bytes() for p in logs.iterdir()}
    est = ["estimate", "--params", str(d / "p.json")]
    refused = [
        ([*est, str(logs), "--out", str(logs)], "is the input"),
        ([*est, str(logs / "a.csv"), str(logs / "b.csv"), "--out", str(logs / "../logs"), "--force"],
         "is the input"),
        ([*est, str(logs), "--out", str(d / "p.json")], "is a file; with several logs --out names a folder"),
        ([*est, str(logs / "a.csv"), str(tmp_path / "other/a.csv"), "--out", str(tmp_path / "o")],
         "would both write"),
        (["identify", str(logs), "--sensor", str(logs / "a.json"), "--out", str(logs)], "is the input"),
        ([*est, str(logs / "a.csv"), "bareword", "--out", str(tmp_path / "o")], "'bareword' is neither"),
        ([*est, str(tmp_path / "empty"), str(logs / "a.csv"), "--out", str(tmp_path / "o")], "no logs"),
    ]
    (tmp_path / "empty").mkdir()
    (tmp_path / "other").mkdir()
    (tmp_path / "other/a.csv").write_bytes((d / "log.csv").read_bytes())
    (logs / "a.json").write_text("{}")  # a --sensor file that the output a.json would be
    before[logs / "a.json"] = b"{}"
    for args, pattern in refused:
        assert main(args) == 2, args
        _one_line(capsys, pattern)
    assert {p: p.read_bytes() for p in logs.iterdir()} == before
    assert not (tmp_path / "o").exists()
    (logs / "a.json").unlink()

    out = tmp_path / "est"
    assert main([*est, str(logs), "--out", str(out)]) == 2
    captured = capsys.readouterr()
    (line,) = captured.err.strip().splitlines()
    assert line.startswith(f"afrjax: error: {logs / 'c.csv'}") and line.endswith("(skipped)"), line
    assert sorted(p.name for p in out.iterdir()) == ["a.csv", "b.csv"]  # no temporary left
    for name in ("a.csv", "b.csv"):  # the one-log form's file, byte for byte
        one = tmp_path / f"one-{name}"
        assert main([*est, str(logs / name), "--out", str(one)]) == 0
        assert (out / name).read_bytes() == one.read_bytes()
    mtime = (out / "a.csv").stat().st_mtime_ns
    assert main([*est, str(logs / "a.csv"), str(logs / "b.csv"), "--out", str(out)]) == 2
    _one_line(capsys, "exists; pass --force")
    assert (out / "a.csv").stat().st_mtime_ns == mtime
    assert main([*est, str(logs / "a.csv"), str(logs / "b.csv"), "--out", str(out), "--force"]) == 0
