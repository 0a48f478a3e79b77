"""The calibration pipeline as commands, and on OpenWAM 1-D gas dynamics (tests/data/openwam).

References: the data makers' own cubic (summary.json) and a Vandermonde least-squares
solve for the bench fit; plain numpy loops for the trivial estimator; the reference
engine's injector deviations for K.
"""
import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from afrjax.cli import main
from afrjax.config import load_config
from afrjax.workflows.logs import load_log_from_config as load_log
from afrjax.workflows.models import observer_settings_from_config
from afrjax.observer import (estimate_log, estimation_errors, trivial_estimation_errors,
                             true_cylinder_afr, window_mean_estimate)
from afrjax.observer.estimate import constant_segments, steady_state_mask
from afrjax.paramsfile import read_params
from afrjax.plant.airflow import kbar_mg_per_kg_h

DATA = Path(__file__).resolve().parent / "data" / "openwam"
FAST = ["identify.population_size=32", "identify.generations=80", "identify.n_seeds=2",
        "identify.progress=false", "identify.rls=false", "sensor.time_constant_s=0.05"]


def _bench_columns():
    lines = [ln for ln in (DATA / "airflow_bench.csv").read_text().splitlines() if not ln.startswith("#")]
    header = lines[0].split(",")
    rows = np.array([[float(x) for x in ln.split(",")] for ln in lines[1:]])
    return header, rows


def test_fit_airflow_matches_least_squares_and_the_data_makers_cubic(tmp_path, capsys):
    out = tmp_path / "airflow.json"
    assert main(["fit-airflow", str(DATA / "airflow_bench.csv"), "--out", str(out)]) == 0
    fit = json.loads(out.read_text())
    header, rows = _bench_columns()
    d, m = rows[:, header.index("ivo_duration_deg")], rows[:, header.index("mdot_kg_h")]
    V = np.stack([d ** 3, d ** 2, d, np.ones_like(d)], axis=1)
    ref, *_ = np.linalg.lstsq(V, m, rcond=None)
    np.testing.assert_allclose(fit["airflow_coeffs"], ref, rtol=1e-6)
    rel = np.abs(V @ ref - m) / m
    assert fit["max_rel_error"] == pytest.approx(rel.max(), rel=1e-6)
    # the data makers fitted the unrounded flows: the same curve to within the rounding
    maker = json.loads((DATA / "summary.json").read_text())["bench"]["cubic_kg_h"]
    grid = np.linspace(205, 235, 7)
    np.testing.assert_allclose(np.polyval(fit["airflow_coeffs"], grid), np.polyval(maker, grid), rtol=2e-5)
    assert fit["airflow_speed_rpm"] == 1600.0 and fit["airflow_range_deg"] == [170.0, 260.0]
    printed = capsys.readouterr().out
    assert f"max relative error {100 * rel.max():.2f} %" in printed
    # the bench's per-cylinder deviations, against the file's own K columns
    K_cols = rows[:, [header.index(f"K_cyl{i}") for i in range(1, 5)]]
    np.testing.assert_allclose(fit["bench_K_cyl"], K_cols, atol=1e-5)  # both rounded


def test_fit_airflow_from_trapped_air_equals_the_flow_fit(tmp_path):
    """``air_mg`` per cylinder and cycle is converted with Kbar: the same cubic."""
    header, rows = _bench_columns()
    d, air = rows[:, header.index("ivo_duration_deg")], rows[:, header.index("air_mg")]
    bench = tmp_path / "bench.csv"
    bench.write_text("# speed_rpm: 1600\nivo_duration_deg,air_mg\n"
                     + "".join(f"{a},{b}\n" for a, b in zip(d, air)))
    assert main(["fit-airflow", str(bench), "--out", str(tmp_path / "a.json")]) == 0
    fit = json.loads((tmp_path / "a.json").read_text())
    ref = np.polyfit(d, air / float(kbar_mg_per_kg_h(1600.0)), 3)
    np.testing.assert_allclose(fit["airflow_coeffs"], ref, rtol=1e-8)
    # the file's mdot_kg_h is the same trapped air in kg/h: the same curve as its own fit
    mdot_fit = np.polyfit(d, rows[:, header.index("mdot_kg_h")], 3)
    np.testing.assert_allclose(np.polyval(fit["airflow_coeffs"], d), np.polyval(mdot_fit, d), rtol=2e-5)


@pytest.mark.parametrize("text, message", [
    ("ivo_duration_deg,flow\n200,80\n210,81\n220,80\n230,78\n", "missing the air flow"),
    ("mdot_kg_h\n80\n", "missing column 'ivo_duration_deg'"),
    ("ivo_duration_deg,mdot_kg_h\n200,80\n210,81\n210,80\n", "at least 4 distinct"),
    ("ivo_duration_deg,mdot_kg_h\n200,80\n210,x\n220,80\n230,78\n", "'x' is not a number"),
    ("ivo_duration_deg,mdot_kg_h\n200,80\n210,-1\n220,80\n230,78\n", "must be positive"),
])
def test_fit_airflow_bad_bench_is_one_line(tmp_path, capsys, text, message):
    bench = tmp_path / "bench.csv"
    bench.write_text(text)
    out = tmp_path / "a.json"
    assert main(["fit-airflow", str(bench), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert message in err and len(err.splitlines()) == 1 and "Traceback" not in err
    assert not out.exists()


def test_fit_airflow_never_overwrites(tmp_path, capsys):
    out = tmp_path / "a.json"
    out.write_text("{}")
    assert main(["fit-airflow", str(DATA / "airflow_bench.csv"), "--out", str(out)]) == 2
    assert out.read_text() == "{}"


def test_window_mean_estimate_against_a_plain_loop():
    log = load_log(DATA / "ivct_steps.csv", load_config([]))
    est = window_mean_estimate(log)
    segs = constant_segments(log.ivo_duration_deg, log.fuel_mg, 4, log.set)
    true = true_cylinder_afr(log.afr_cylinder, log.cylinder, 4)
    worst = 0.0
    for start, stop in segs:
        n_win = (stop - start) // 2
        window = range(stop - n_win, stop)
        total = 0.0
        for k in window:
            total += log.afr_sensor[k]
        level = total / n_win
        for k in range(start, stop):
            for c in range(4):
                assert est[k, c] == pytest.approx(level, rel=1e-12)
        for c in range(4):
            tm = sum(true[k, c] for k in window) / n_win
            worst = max(worst, abs(level - tm) / tm)
    assert trivial_estimation_errors(log).steady_max_vs_mean == pytest.approx(worst, rel=1e-10)


@pytest.fixture(scope="module")
def openwam_run():
    from afrjax.workflows.openwam import openwam_validation

    return openwam_validation(load_config(FAST + ["engine.fuel_mg=28.382"]), DATA)


def test_openwam_pipeline_uses_no_truth(openwam_run, tmp_path):
    """Scrambling every truth column changes neither the parameters nor the estimates."""
    from afrjax.workflows.openwam import openwam_validation

    rng = np.random.default_rng(0)
    for name in ("airflow_bench.csv", "identification.csv", "ivct_steps.csv"):
        text = (DATA / name).read_text()
        if name != "airflow_bench.csv":
            lines = text.splitlines()
            i = next(j for j, ln in enumerate(lines) if not ln.startswith("#"))
            col = lines[i].split(",").index("afr_cylinder")
            for j in range(i + 1, len(lines)):
                cells = lines[j].split(",")
                cells[col] = f"{rng.uniform(10, 20):.4f}"
                lines[j] = ",".join(cells)
            text = "\n".join(lines) + "\n"
        (tmp_path / name).write_text(text)
    other = openwam_validation(load_config(FAST + ["engine.fuel_mg=28.382"]), tmp_path)
    a, b = openwam_run["_arrays"], other["_arrays"]
    np.testing.assert_array_equal(a["params"].K, b["params"].K)
    np.testing.assert_array_equal(a["params"].c, b["params"].c)
    for model in a["estimates"]:
        np.testing.assert_array_equal(a["estimates"][model], b["estimates"][model])


def test_openwam_pipeline_fit_and_estimates(openwam_run):
    m = openwam_run
    ident = m["identified"]
    # no model driven by the per-set inputs fits below the sets' own scatter
    assert m["floors"]["steady_sets"] <= ident["fitness"] < 1.5 * m["floors"]["steady_sets"]
    assert m["bench"]["max_rel_error"] < 0.004
    e = m["errors"]
    # the known-input observer adds to the trivial estimator on the steps; the sensor-only
    # augmented one does not (README, OpenWAM)
    ki, tr = e["known-input"]["steps_only"], e["trivial"]["steps_only"]
    assert ki["steady_max_vs_window_mean"] < 0.8 * tr["steady_max_vs_window_mean"]
    assert ki["steady_max_vs_window_mean"] < e["augmented"]["steps_only"]["steady_max_vs_window_mean"]
    # the gas at the sensor is leaner than the trapped charge
    assert 0.002 < m["level_offset_sensor_vs_trapped"] < 0.006


def test_identify_airflow_file_reaches_params_and_estimate(tmp_path, capsys):
    af = tmp_path / "airflow.json"
    assert main(["fit-airflow", str(DATA / "airflow_bench.csv"), "--out", str(af)]) == 0
    params = tmp_path / "params.json"
    assert main(["identify", str(DATA / "identification.csv"), "--airflow", str(af), "--out", str(params),
                 *FAST]) == 0
    p = read_params(params)
    coeffs = json.loads(af.read_text())["airflow_coeffs"]
    assert p.extra["airflow"]["airflow_coeffs"] == coeffs
    np.testing.assert_allclose(np.asarray(p.event_model_params().airflow_coeffs), coeffs, rtol=0)
    est = tmp_path / "est.csv"
    assert main(["estimate", str(DATA / "ivct_steps.csv"), "--params", str(params), "--out", str(est),
                 "observer.model=known-input"]) == 0
    cap = capsys.readouterr()
    assert "trivial estimator" in cap.out and est.exists()
    assert "cylinder differences" not in cap.err  # this engine's cubic: the model fits (4.5 against 4.1)
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"airflow_coeffs": [1, 2, 3]}))
    assert main(["identify", str(DATA / "identification.csv"), "--airflow", str(bad), "--out",
                 str(tmp_path / "p2.json"), *FAST]) == 2
    assert "missing key 'airflow_speed_rpm'" in capsys.readouterr().err


def test_a_model_that_fits_worse_than_no_cylinder_differences_says_so_in_identify_and_estimate(tmp_path, capsys):
    """OpenWAM's engine identified with the paper's air-flow cubic (no ``--airflow``): the
    model fits the steady sets 15 times worse than every phase at its set's mean reading,
    and the estimate is 30 % off. ``identify`` says so, names the cubic, and ``estimate``
    repeats it. Reference for the no-pattern fitness: a plain loop over the log's sets and
    phases (the settled part as the identification takes it)."""
    from afrjax.fit_check import pattern_fit_fails

    params = tmp_path / "params.json"
    assert main(["identify", str(DATA / "identification.csv"), "--out", str(params), *FAST]) == 0
    lines = [ln for ln in capsys.readouterr().err.splitlines() if "cylinder differences" in ln]
    assert len(lines) == 1 and "paper's engine's" in lines[0] and "--airflow" in lines[0], lines
    p = read_params(params)
    cfg = load_config(FAST)
    log = load_log(DATA / "identification.csv", cfg)
    sq, n, n_cyl = 0.0, 0, log.n_cyl
    for sid in np.unique(log.set):
        idx = np.nonzero(log.set == sid)[0]
        idx = idx[int(np.ceil(cfg.identify.settle_fraction * len(idx))):]
        y = {ph: [log.afr_sensor[k] for k in idx if log.event[k] % n_cyl == ph and np.isfinite(log.afr_sensor[k])]
             for ph in range(n_cyl)}
        level = sum(sum(v) for v in y.values()) / sum(len(v) for v in y.values())
        for v in y.values():
            sq += sum((x - level) ** 2 for x in v)
            n += len(v)
    assert p.extra["fitness_no_pattern"] == pytest.approx(100 * np.sqrt(sq / n), rel=1e-9)
    assert p.extra["fitness"] > 10 * p.extra["fitness_no_pattern"]
    est = tmp_path / "est.csv"
    assert main(["estimate", str(DATA / "ivct_steps.csv"), "--params", str(params), "--out", str(est)]) == 0
    err = capsys.readouterr().err
    assert sum("not to be trusted" in ln for ln in err.splitlines()) == 1, err
    assert "gate_chi2" not in err  # no outlier hint: the gate would reject what the wrong model mispredicts
    # a map names how many of its points fail (one here; the others as if they fitted)
    from afrjax.observer.estimate import warn_params_fit
    from afrjax.paramsmap import ParamsMap

    fits = replace(p, extra={**p.extra, "fitness": p.extra["fitness_no_pattern"]})
    pmap = ParamsMap([1000.0, 2000.0], [190.0, 240.0], "ivo_duration_deg", [[fits, p], [fits, fits]])
    with pytest.warns(UserWarning, match="1 of the map's 4 points fit"):
        warn_params_fit(load_log(DATA / "ivct_steps.csv", cfg), pmap)
    assert warn_params_fit(load_log(DATA / "ivct_steps.csv", cfg), fits) is None
    # a cubic only 10 % of the way from the engine's bench to the paper's: the estimate is
    # about 20 % off (the trivial estimator 3.7 %), and the check fires; with the bench's own
    # cubic it is silent (test_identify_airflow_file_reaches_params_and_estimate)
    af = tmp_path / "airflow.json"
    assert main(["fit-airflow", str(DATA / "airflow_bench.csv"), "--out", str(af)]) == 0
    bench = json.loads(af.read_text())
    paper = load_config([]).engine.airflow_coeffs
    near = tmp_path / "near.json"
    near.write_text(json.dumps({**bench, "airflow_coeffs": [0.9 * a + 0.1 * b
                                                             for a, b in zip(bench["airflow_coeffs"], paper)]}))
    assert main(["identify", str(DATA / "identification.csv"), "--airflow", str(near), "--out",
                 str(tmp_path / "near_params.json"), *FAST]) == 0
    lines = [ln for ln in capsys.readouterr().err.splitlines() if "cylinder differences" in ln]
    assert len(lines) == 1 and "this engine's?" in lines[0], lines  # not the paper's cubic: asked, not told
    # where no test fires: within 1.3x, or a tiny pattern missed by a tiny amount (a balanced,
    # noise-free engine), or no numbers (files from before)
    assert pattern_fit_fails(60.6, 4.12, 14.6) and not pattern_fit_fails(4.49, 4.12, 14.6)
    assert not pattern_fit_fails(3e-4, 1e-4, 14.6) and not pattern_fit_fails(None, 4.12, 14.6)


ENGINE = ["plant=engine",
          "scenarios.ivct_steps.step_cycles=30", *FAST[:-1]]
#: the same cylinder A/F pattern from the air side (K) and from the fuel side (injectors)
AIR_SIDE = ["engine.K=[-0.029126,0.020408,0.0,-0.038462]", "engine.injector_deviation=[0.0,0.0,0.0,0.0]"]
FUEL_SIDE = ["engine.K=[0.0,0.0,0.0,0.0]", "engine.injector_deviation=[0.03,-0.02,0.0,0.04]"]


def _identify_engine(side, extra=()):
    from afrjax.workflows.scenarios import simulate_log, true_params
    from afrjax.workflows.identify import identify_log

    cfg = load_config(ENGINE + side + ["scenario=identification", *extra])
    log = simulate_log(cfg)
    return identify_log(replace(log, afr_cylinder=None), cfg, variant="model"), np.asarray(true_params(cfg).K)


def test_K_from_the_air_side_and_known_input_estimates_on_the_reference_engine():
    """A strong alternating pattern from charge deviations: K recovered, and the
    known-input observer within 1 % on the valve steps, a fifth of the trivial's error."""
    from afrjax.workflows.scenarios import simulate_log

    params, K_true = _identify_engine(AIR_SIDE)
    assert params.deviation == "air"  # mixing.deviation=auto: the charge deviations fit better on the air
    np.testing.assert_allclose(params.K, K_true, atol=0.004)
    steps = simulate_log(load_config(ENGINE + AIR_SIDE + ["scenario=ivct-steps", "seed=7"]))
    ocfg = observer_settings_from_config(load_config(ENGINE + ["observer.model=known-input"]))
    est = estimate_log(replace(steps, afr_cylinder=None), params, ocfg, warn=False)
    e = estimation_errors(est.afr_est, est.afr_cylinder_est, steps)
    assert e.steady_max_vs_mean < 0.2 * trivial_estimation_errors(steps).steady_max_vs_mean
    assert e.steady_max_vs_mean < 0.01


def test_K_from_injector_deviations_on_the_reference_engine():
    """Commanded fuel logged, delivered fuel off by [3, -2, 0, 4] %: the effective
    deviations (1 + K) / (1 + dev) - 1 are identified with the defaults (``mixing.deviation=auto``
    finds the deviation on the fuel side: the pulses' fuel weighs them in the mixture). Mixing
    by A/F, or by mass with K on the air, gets the alternating part of K wrong by about half."""
    params, K_true = _identify_engine(FUEL_SIDE)
    assert params.deviation == "fuel"
    fits = params.extra["deviation_fitness"]
    assert fits["fuel"] < 0.95 * fits["air"], fits
    np.testing.assert_allclose(params.K, K_true, atol=0.004)
    for side in (["mixing.by=afr"], ["mixing.deviation=air"]):
        wrong, _ = _identify_engine(FUEL_SIDE, side)
        assert np.max(np.abs(np.asarray(wrong.K) - K_true)) > 0.008, (side, wrong.K)
