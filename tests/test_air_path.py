"""Conventional engines: the charge air path (``air_mg`` given) beside the EMVT cubic."""
import json

import jax.numpy as jnp
import numpy as np

from afrjax.cli import main
from afrjax.config import load_config
from afrjax.data.eventlog import EventLog, read_event_log
from afrjax.data.measurement import Channel, Measurement
from afrjax.identify.datasets import steady_data
from afrjax.identify.objective import OBJECTIVES, ObjectiveSpec
from afrjax.observer.known_input_log import charge_effects
from afrjax.plant.event_model import EventInputs, make_params, periodic_steady_state, simulate
from afrjax.workflows.identify import identify_logs
from afrjax.workflows.logs import resample_from_config
from afrjax.workflows.scenarios import simulate_log

from _measurement import retime

COEFFS = np.array([-6.5e-4, 0.3, -42.0, 1900.0])  # a cubic of the paper's shape [kg/h]
FIT_RPM = 1600.0
FO = [1, 3, 4, 2]
SMALL_ID = ["scenarios.identification.n_sets=12", "scenarios.identification.set_cycles=16",
            "identify.generations=40", "identify.population_size=24", "identify.n_seeds=4",
            "identify.polish_steps=20", "identify.progress=false", "identify.rls=false"]


def _cubic_charge_mg(d, speed, n_cyl=4):
    """The charge ``Kbar m_dot(d)`` in plain numpy (eqs. 8-9): kg/h at the fit speed, scaled
    with speed, to mg per cylinder and cycle."""
    flow_kg_h = np.polyval(COEFFS, d) * speed / FIT_RPM
    return flow_kg_h * 1e6 / 3600.0 * 120.0 / (speed * n_cyl)


def _log_pair(n_cycles=30, seed=0):
    """The same random log on both air paths: valve durations, and ``air_mg`` the cubic's
    value of them (every cylinder of a cycle at one duration, as a conventional engine)."""
    rng = np.random.default_rng(seed)
    n = 4 * n_cycles
    per_cycle = np.repeat(rng.uniform(200, 235, n_cycles // 10), 10)
    d = np.repeat(per_cycle, 4)
    speed = np.full(n, 2100.0)
    fuel = np.repeat(rng.uniform(21, 25, (n_cycles // 10, 4)), 10, axis=0).reshape(-1)
    cyl = np.tile(FO, n_cycles)
    y = 14.7 + 0.1 * rng.standard_normal(n)
    sets = np.repeat(np.arange(n_cycles // 10), 40)
    common = dict(event=np.arange(n), cylinder=cyl, speed_rpm=speed, fuel_mg=fuel, afr_sensor=y,
                  firing_order=tuple(FO), set=sets)
    return (EventLog(ivo_duration_deg=d, **common),
            EventLog(ivo_duration_deg=None, air_mg=_cubic_charge_mg(d, speed), **common))


def test_charge_path_reproduces_the_emvt_path_exactly():
    emvt, charge = _log_pair()
    assert (emvt.air_path, charge.air_path) == ("emvt", "charge")
    p = make_params([0.03, -0.02, 0.01, -0.02], [0.5, 0.3, 0.15, 0.05], 0.05, 2.3, COEFFS, FIT_RPM)
    a, b = simulate(p, emvt.inputs()), simulate(p, charge.inputs())
    np.testing.assert_allclose(b.afr_sensor, a.afr_sensor, rtol=1e-12)
    np.testing.assert_allclose(b.afr_cylinder, a.afr_cylinder, rtol=1e-12)
    # the identification's steady objective and the known-input observer's charge effects
    spec = ObjectiveSpec("steady", "zoh", 12)
    ra = OBJECTIVES["steady"].residuals(p, steady_data(emvt)[0], spec)
    rb = OBJECTIVES["steady"].residuals(p, steady_data(charge)[0], spec)
    np.testing.assert_allclose(rb, ra, rtol=1e-10, atol=1e-10)
    for x, y in zip(charge_effects(charge, COEFFS, FIT_RPM), charge_effects(emvt, COEFFS, FIT_RPM)):
        np.testing.assert_allclose(x, y, rtol=1e-12)
    # the periodic steady state of one cycle on each path
    cyc = jnp.asarray(np.arange(4)[:, None] * np.ones((1, 3), int), jnp.int32)
    d = jnp.asarray(np.array([[205.0, 220.0, 233.0]] * 4))
    fuel, speed = jnp.full((4, 3), 23.0), jnp.full((4, 3), 1800.0)
    ss_a = periodic_steady_state(p, EventInputs(cyc, d, fuel, speed))
    ss_b = periodic_steady_state(p, EventInputs(cyc, None, fuel, speed, jnp.asarray(_cubic_charge_mg(np.asarray(d), 1800.0))))
    np.testing.assert_allclose(ss_b.afr_sensor, ss_a.afr_sensor, rtol=1e-12)


def test_identify_on_a_charge_log_recovers_K_within_its_standard_errors():
    K = np.array([0.03, -0.02, 0.045, -0.01])
    dev = np.array([0.02, 0.0, -0.03, 0.01])
    over = ["plant=event", "engine.air_path=charge", f"engine.K=[{','.join(map(str, K))}]",
            f"engine.injector_deviation=[{','.join(map(str, dev))}]", *SMALL_ID]
    seeds = (0, 1, 2)
    logs = [simulate_log(load_config([*over, f"seed={s}"])) for s in seeds]
    for log in logs:
        assert log.ivo_duration_deg is None and log.air_mg is not None
    results = identify_logs(logs, load_config(over), sources=[f"seed{s}" for s in seeds])
    # the cylinder's charge is air_mg (1 + K_i), air_mg the cylinders' mean true charge;
    # the injector deviation folds into K
    truth = (1 + K) / (1 + K.mean()) / (1 + dev) - 1
    for res in results:
        assert res.air_path == "charge"
        se = np.asarray(res.extra["std_errors"]["K"], float)
        assert np.all(se > 0) and np.all(se < 0.01)
        np.testing.assert_array_less(np.abs(np.asarray(res.K) - truth), 3 * se)


def _cli(args, capsys):
    rc = main([str(a) for a in args])
    return rc, capsys.readouterr()


def test_cli_round_trip_on_an_engine_charge_log_without_valve_durations(tmp_path, capsys):
    over = ["plant=engine", "engine.air_path=charge", *SMALL_ID, "scenarios.ivct_steps.step_cycles=30"]
    ident, params, steps, est = (tmp_path / n for n in ("id.csv", "p.json", "steps.csv", "est.csv"))
    assert _cli(["simulate", "--out", ident, "scenario=identification", *over], capsys)[0] == 0
    assert _cli(["simulate", "--out", steps, "scenario=ivct-steps", *over], capsys)[0] == 0
    header = [ln for ln in steps.read_text().splitlines() if not ln.startswith("#")][0].split(",")
    assert "air_mg" in header and "ivo_duration_deg" not in header
    # identify and estimate with the defaults (engine.air_path=auto: by the log's columns)
    assert _cli(["identify", ident, "--out", params, "--no-progress", *SMALL_ID], capsys)[0] == 0
    assert json.loads(params.read_text())["air_path"] == "charge"
    rc, out = _cli(["estimate", steps, "--params", params, "--out", est], capsys)
    assert rc == 0, out.err
    line = [ln for ln in out.out.splitlines() if ln.startswith("max relative error")][0]
    ours = float(line.split("against the steady windows' mean true A/F ")[1].split(" %")[0])
    trivial = [ln for ln in out.out.splitlines() if ln.startswith("trivial")][0]
    theirs = float(trivial.split("mean true A/F ")[1].split(" %")[0])
    assert ours < 0.25 * theirs, (ours, theirs)


def test_import_maps_a_maf_channel_to_the_charge_in_closed_form():
    cfg = load_config(["scenario=ivct-steps", "scenarios.ivct_steps.step_cycles=6"])
    meas, _ = retime(simulate_log(cfg))
    t = meas.channels["fuel_mg"].time_s
    a, b = 40.0, 30.0  # g/s: linear in time, so the interpolation at the intake is exact
    channels = {**meas.channels, "maf": Channel("maf", t, a + b * t)}
    speed = float(cfg.engine.speed_rpm)
    for unit, scale in (("g/s", 3.6), ("kg/h", 1.0)):
        log = resample_from_config(Measurement(channels, "<maf>"),
                                   load_config(["channels.crank_angle=crank", "channels.maf=maf",
                                                f"channels.maf_unit={unit}"]))
        assert log.air_path == "charge" and log.ivo_duration_deg is None
        t_in = log.time_s - 450.0 / (6.0 * speed)  # channels.input_lead_deg before the event
        kg_h = (a + b * t_in) * scale
        expected = kg_h * 1e6 / 3600.0 * 120.0 / (speed * 4)  # mg per cylinder and cycle
        np.testing.assert_allclose(log.air_mg, expected, rtol=1e-9)


def _charge_csv(path, *, drop=()):
    emvt, charge = _log_pair()
    cols = {"event": charge.event, "cylinder": charge.cylinder, "speed_rpm": charge.speed_rpm,
            "air_mg": charge.air_mg, "ivo_duration_deg": emvt.ivo_duration_deg, "fuel_mg": charge.fuel_mg,
            "afr_sensor": charge.afr_sensor}
    cols = {k: v for k, v in cols.items() if k not in drop}
    rows = [",".join(cols)] + [",".join(repr(float(v[i])) if k not in ("event", "cylinder") else str(int(v[i]))
                                        for k, v in cols.items()) for i in range(len(charge.event))]
    path.write_text("# firing_order: 1-3-4-2\n" + "\n".join(rows) + "\n")
    return path


def test_air_path_selection_and_refusals_are_one_line(tmp_path, capsys):
    both = _charge_csv(tmp_path / "both.csv")
    charge_only = _charge_csv(tmp_path / "charge.csv", drop=("ivo_duration_deg",))
    emvt_only = _charge_csv(tmp_path / "emvt.csv", drop=("air_mg",))
    neither = _charge_csv(tmp_path / "neither.csv", drop=("air_mg", "ivo_duration_deg"))
    assert read_event_log(both).air_path == "emvt"  # auto: the valve durations where given
    assert read_event_log(charge_only).air_path == "charge"
    emvt_params = tmp_path / "emvt.json"
    emvt_params.write_text(json.dumps({"c": [0.5, 0.3, 0.2], "K": [0, 0, 0, 0], "time_constant_s": 0.05,
                                       "delay_s": 0.0375, "discretisation": "zoh"}))
    charge_params = tmp_path / "charge.json"
    charge_params.write_text(json.dumps({**json.loads(emvt_params.read_text()), "air_path": "charge"}))
    cases = [
        (["estimate", charge_only, "--params", emvt_params], "parameters come from the emvt air path"),
        (["estimate", emvt_only, "--params", charge_params], "parameters come from the charge air path"),
        (["estimate", charge_only, "--params", emvt_params, "engine.air_path=emvt"],
         "engine.air_path=emvt needs a column 'ivo_duration_deg'"),
        (["estimate", emvt_only, "--params", charge_params, "engine.air_path=charge"],
         "engine.air_path=charge needs a column 'air_mg'"),
        (["estimate", neither, "--params", emvt_params], "missing the load"),
        (["identify", neither, "--no-progress"], "missing the load"),
        (["estimate", both, "--params", charge_params], "or set engine.air_path=charge"),
        (["estimate", emvt_only, "--params", emvt_params, "engine.air_path=bogus"], "engine.air_path"),
    ]
    for args, text in cases:
        rc, out = _cli([*args, "--out", tmp_path / "o.file"], capsys)
        err = out.err.strip()
        assert rc == 2 and "\n" not in err and text in err and "Traceback" not in err, (args, err)
    # a log with both columns, on the charge path by the config: the charge parameters work
    rc, out = _cli(["estimate", both, "--params", charge_params, "--out", tmp_path / "e.csv",
                    "engine.air_path=charge"], capsys)
    assert rc == 0, out.err


def test_simulated_charge_log_is_the_cycle_mean_true_charge_with_the_ecu_error():
    over = ["plant=event", "scenario=ivct-steps", "scenarios.ivct_steps.step_cycles=6", "engine.air_path=charge",
            "engine.injector_deviation=[0.02,0,-0.03,0.01]"]
    clean = simulate_log(load_config(over))
    noisy = simulate_log(load_config([*over, "engine.air_error_std=0.01"]))
    # the true charge of each event: its A/F times the fuel the injector delivered
    dev = np.array([0.02, 0.0, -0.03, 0.01])
    true_air = clean.afr_cylinder * clean.fuel_mg * (1 + dev[clean.cylinder - 1])
    cycle_mean = true_air.reshape(-1, 4).mean(axis=1)
    np.testing.assert_allclose(clean.air_mg, np.repeat(cycle_mean, 4), rtol=1e-8)
    ratio = (noisy.air_mg / clean.air_mg).reshape(-1, 4)
    np.testing.assert_allclose(ratio, ratio[:, :1] * np.ones((1, 4)), rtol=1e-8)  # one error per cycle
    assert 0.007 < np.std(ratio[:, 0] - 1) < 0.013 and abs(np.mean(ratio[:, 0] - 1)) < 0.004
    np.testing.assert_array_equal(noisy.afr_cylinder, clean.afr_cylinder)  # the plant is untouched


def test_simulated_charge_log_of_the_reference_engine_knows_the_load_not_the_cycle_scatter():
    """``engine.ecu_charge=nominal`` (default): the ECU's charge is the cubic's charge of the
    cycle's load (closed form below), the same at every cycle of a steady segment, while the
    cylinders' true charges scatter about it; ``cycle_mean`` is each cycle's mean true charge."""
    over = ["plant=engine", "scenario=ivct-steps", "scenarios.ivct_steps.step_cycles=12", "engine.air_path=charge"]
    cfg = load_config(over)
    nominal = simulate_log(cfg)
    mean = simulate_log(load_config([*over, "engine.ecu_charge=cycle_mean"]))
    np.testing.assert_array_equal(mean.afr_cylinder, nominal.afr_cylinder)  # the plant is untouched
    true_air = nominal.afr_cylinder * nominal.fuel_mg  # no injector deviation here
    np.testing.assert_allclose(mean.air_mg, np.repeat(true_air.reshape(-1, 4).mean(axis=1), 4), rtol=1e-8)
    # the closed form: Kbar (1 + K_i) m_dot(d) averaged over the cylinders, d each cycle's load
    e = cfg.engine
    speed = nominal.speed_rpm.reshape(-1, 4)[:, 0]
    # the load of each cycle: the scenario's common duration, read back from the ECU's own
    # closed form would be circular, so take it from the EMVT log of the same scenario
    emvt = simulate_log(load_config([*over[:-1], "plant=event"]))
    d = emvt.ivo_duration_deg.reshape(-1, 4).mean(axis=1)
    flow_kg_h = np.polyval(np.asarray(e.airflow_coeffs, float), d) * speed / float(e.airflow_speed_rpm)
    mg = flow_kg_h * 1e6 / 3600.0 * 120.0 / (speed * 4)
    expect = mg * np.mean(1.0 + np.asarray(e.K, float))
    np.testing.assert_allclose(nominal.air_mg, np.repeat(expect, 4), rtol=1e-5)
    # the true charges scatter about it by the engine's 0.5 %, the ECU's does not follow
    ratio = true_air / nominal.air_mg
    cyl = nominal.cylinder - 1
    dev = np.array([np.mean(ratio[cyl == i]) for i in range(4)]) - 1 - np.asarray(e.K, float) + np.mean(e.K)
    assert np.max(np.abs(dev)) < 0.004
    assert 0.0015 < np.std(ratio.reshape(-1, 4).mean(axis=1)) < 0.0035
