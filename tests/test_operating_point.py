"""The operating point as one setting (``engine.speed_rpm``, ``engine.ivo_base_deg``), speed
transients (the ``speed-ramp`` scenario; speed is not an input step for ``q_step`` or the
scorer's steady windows), against independent numpy arithmetic."""
import jax
import jax.numpy as jnp
import math

import numpy as np
import pytest

from afrjax.cli import main
from afrjax.config import load_config, sensor_delay_s
from afrjax.data.eventlog import read_event_log
from afrjax.observer import constant_segments, estimate_log, initial_state, kalman_filter
from afrjax.observer.models import n_cyl_of
from afrjax.paramsfile import IdentifiedParams
from afrjax.workflows.models import effective_taps_from_config, observer_settings_from_config
from afrjax.workflows.scenarios import make_scenario, simulate_log, true_params

from _reference import np_simulate

FO = np.array([1, 3, 4, 2])
#: the paper's Fig. 5 steps (deg CA, cylinder order) and identification range, around 220
PAPER_STEPS = np.array([[220, 220, 220, 220], [210, 220, 228, 220], [210, 232, 228, 214],
                        [224, 216, 212, 230]], float)
PAPER_SWEEP = np.array([214.0, 226.0, 218.0, 222.0])
SCENARIOS = ["identification", "ivct-steps", "sensor-step", "speed-sweep", "speed-ramp"]
SMALL = ["scenarios.identification.n_sets=3", "scenarios.ivct_steps.step_cycles=5",
         "scenarios.sensor_step.segment_cycles=4", "scenarios.speed_sweep.cycles_per_speed=3",
         "scenarios.speed_ramp.ramp_cycles=30"]


def np_stoich_fuel_mg(ivo_deg, speed_rpm, coeffs=(-0.0000209, 0.00444, 0.31, 7.0848), ref_rpm=1600.0,
                      n_cyl=4, afr=14.7):
    """Eq. 8 (kg/h at the fit speed, scaled with speed), Kbar = 1e6/3600 * 120 / (n n_cyl)."""
    flow_kg_h = np.polyval(coeffs, ivo_deg) * speed_rpm / ref_rpm
    return 1e6 / 3600.0 * 120.0 / (speed_rpm * n_cyl) * flow_kg_h / afr


def scenario(overrides, name):
    return make_scenario(load_config(SMALL + [f"scenario={name}"] + overrides), jax.random.PRNGKey(4))


def per_cycle(x):
    """Per-event values (firing order) -> (n_cycles, n_cyl) in cylinder order."""
    x = np.asarray(x).reshape(-1, 4)
    out = np.empty_like(x)
    out[:, FO - 1] = x
    return out


def test_defaults_are_the_papers_operating_point():
    cfg = load_config()
    assert cfg.engine.ivo_base_deg == 220.0 and cfg.engine.speed_rpm == 1600.0
    steps = scenario([], "ivct-steps")
    np.testing.assert_array_equal(per_cycle(steps.ivo_duration_deg)[::5], PAPER_STEPS)
    np.testing.assert_array_equal(per_cycle(scenario([], "speed-sweep").ivo_duration_deg)[0], PAPER_SWEEP)
    np.testing.assert_array_equal(scenario([], "sensor-step").ivo_duration_deg, 220.0)
    ident = scenario([], "identification").ivo_duration_deg
    assert 205.0 <= ident.min() and ident.max() <= 235.0
    # the fuel is stoichiometric at the base duration (the paper's 23.96 mg)
    np.testing.assert_allclose(steps.fuel_mg, np_stoich_fuel_mg(220.0, 1600.0), rtol=1e-9)
    assert abs(steps.fuel_mg[0] - 23.96) < 0.01


@pytest.mark.parametrize("name", SCENARIOS)
def test_the_base_duration_moves_every_scenario(name):
    """engine.ivo_base_deg=190 alone: every duration 30 deg lower, the fuel stoichiometric
    at 190 (eq. 8 by hand), speed and timing unchanged."""
    a, b = scenario([], name), scenario(["engine.ivo_base_deg=190"], name)
    np.testing.assert_allclose(b.ivo_duration_deg, a.ivo_duration_deg - 30.0, atol=1e-4)
    np.testing.assert_array_equal(b.speed_rpm, a.speed_rpm)
    np.testing.assert_array_equal(b.cylinder, a.cylinder)
    fuel_ratio = np_stoich_fuel_mg(190.0, 1600.0) / np_stoich_fuel_mg(220.0, 1600.0)
    np.testing.assert_allclose(b.fuel_mg, a.fuel_mg * fuel_ratio, rtol=1e-8)
    np.testing.assert_allclose(b.fuel_mg.max() / (1 + (name == "sensor-step") * 0.1),
                               np_stoich_fuel_mg(190.0, 1600.0), rtol=1e-8)
    if name == "identification":
        assert 175.0 <= b.ivo_duration_deg.min() and b.ivo_duration_deg.max() <= 205.0


@pytest.mark.parametrize("name", ["identification", "ivct-steps", "sensor-step"])
def test_the_speed_moves_every_scenario_at_one_speed(name):
    """engine.speed_rpm=3000 alone: those scenarios run at 3000 rpm, same durations (the
    identification sets: the same sets, each held its ``set_s`` seconds, so for more cycles);
    the fuel per injection stays (eq. 8 scaled at constant volumetric efficiency)."""
    a, b = scenario([], name), scenario(["engine.speed_rpm=3000"], name)
    np.testing.assert_array_equal(b.speed_rpm, 3000.0)
    if name == "identification":
        n_a, n_b = (round(2.25 * v / 120.0) for v in (1600.0, 3000.0))  # cycles of 2.25 s
        sets = lambda s, n: per_cycle(s.ivo_duration_deg).reshape(-1, n, 4)
        np.testing.assert_array_equal(sets(b, n_b), np.repeat(sets(a, n_a)[:, :1], n_b, axis=1))
        a = a._replace(fuel_mg=np.resize(a.fuel_mg, b.fuel_mg.shape))  # constant fuel
    else:
        np.testing.assert_array_equal(b.ivo_duration_deg, a.ivo_duration_deg)
    np.testing.assert_allclose(b.fuel_mg, a.fuel_mg * np_stoich_fuel_mg(220.0, 3000.0)
                               / np_stoich_fuel_mg(220.0, 1600.0), rtol=1e-8)


@pytest.mark.parametrize("name", ["speed-sweep", "speed-ramp"])
def test_the_speed_scenarios_keep_their_own_speeds(name):
    a, b = scenario([], name), scenario(["engine.speed_rpm=3000"], name)
    np.testing.assert_array_equal(b.speed_rpm, a.speed_rpm)
    np.testing.assert_array_equal(b.ivo_duration_deg, a.ivo_duration_deg)
    np.testing.assert_allclose(b.fuel_mg, a.fuel_mg, rtol=1e-9)  # constant volumetric efficiency


def test_explicit_values_hold_whatever_the_base():
    over = ["engine.ivo_base_deg=190", "engine.fuel_mg=25.0"]
    ident = scenario(over + ["scenarios.identification.ivo_min_deg=200",
                             "scenarios.identification.ivo_max_deg=201"], "identification")
    assert 200.0 <= ident.ivo_duration_deg.min() and ident.ivo_duration_deg.max() <= 201.0
    assert np.all(ident.fuel_mg == 25.0)
    rows = [[200.0, 201.0, 202.0, 203.0], [204.0, 205.0, 206.0, 207.0]]
    steps = scenario(over + [f"scenarios.ivct_steps.ivo_steps_deg={rows}".replace(" ", "")], "ivct-steps")
    np.testing.assert_array_equal(per_cycle(steps.ivo_duration_deg)[::5], rows)
    one = scenario(over + ["scenarios.sensor_step.ivo_duration_deg=205"], "sensor-step")
    np.testing.assert_array_equal(one.ivo_duration_deg, 205.0)
    # a span around the base, and a base outside the air-flow fit named by its key
    span = scenario(["engine.ivo_base_deg=200", "scenarios.identification.ivo_span_deg=2"], "identification")
    assert 198.0 <= span.ivo_duration_deg.min() and span.ivo_duration_deg.max() <= 202.0
    with pytest.raises(Exception, match="engine.ivo_base_deg"):
        load_config(["engine.ivo_base_deg=300"])
    with pytest.raises(Exception, match="around engine.ivo_base_deg"):
        load_config(["engine.ivo_base_deg=255"])


def test_effective_taps_follow_the_base(monkeypatch):
    """The engine's effective taps are fitted at the operating point's range and fuel."""
    seen = {}
    import afrjax.workflows.models as models

    monkeypatch.setattr(models, "effective_taps", lambda *a, **k: seen.update(k))
    effective_taps_from_config(load_config(["engine.ivo_base_deg=190"]))
    assert seen["ivo_range_deg"] == (175.0, 205.0)
    np.testing.assert_allclose(seen["fuel_mg"], np_stoich_fuel_mg(190.0, 1600.0), rtol=1e-9)


# --- speed-ramp ----------------------------------------------------------------------

def test_speed_ramp_profile_and_steps():
    """1200 -> 3000 rpm linearly over 300 cycles, event by event; the ivct-steps rows in
    turn, 60 cycles each; fuel constant."""
    sc = make_scenario(load_config(["scenario=speed-ramp"]), jax.random.PRNGKey(0))
    n = 300 * 4
    k = np.arange(n)
    np.testing.assert_allclose(sc.speed_rpm, 1200.0 + 1800.0 * k / (n - 1), atol=1e-6)
    np.testing.assert_array_equal(sc.cylinder, np.tile(FO, 300))
    rows = PAPER_STEPS[[0, 1, 2, 3, 0]]
    np.testing.assert_array_equal(per_cycle(sc.ivo_duration_deg), np.repeat(rows, 60, axis=0))
    assert np.ptp(sc.fuel_mg) == 0 and sc.set is None
    # the steady windows come from the valve steps only, not from the speed
    assert constant_segments(sc.ivo_duration_deg, sc.fuel_mg, 4) == [(240 * i, 240 * (i + 1)) for i in range(5)]


def test_speed_ramp_on_the_event_plant_is_the_event_model(tmp_path):
    out = tmp_path / "ramp.csv"
    assert main(["simulate", "--out", str(out), "plant=event", "scenario=speed-ramp",
                 "scenarios.speed_ramp.ramp_cycles=40", "scenarios.speed_ramp.step_cycles=10",
                 "sensor.noise_std=0"]) == 0
    log = read_event_log(out)
    assert log.meta["scenario"] == "speed-ramp"
    np.testing.assert_allclose(log.speed_rpm, np.linspace(1200.0, 3000.0, 160), atol=1e-6)
    cfg = load_config(["scenario=speed-ramp"])
    # the delay in seconds (0.0375 s) at each event's speed, less the phase the log was sampled at
    delay_events = 0.0375 * log.speed_rpm * 4 / 120.0 - log.phase_deg() / 180.0
    assert np.ptp(delay_events + log.phase_deg() / 180.0) > 1.0  # 1.5 events at 1200 rpm, 3.75 at 3000
    _, _, y = np_simulate(np.asarray(true_params(cfg).K), list(cfg.mixing.c), 0.05, delay_events,
                          (-0.0000209, 0.00444, 0.31, 7.0848), 1600.0, log.cylinder - 1,
                          log.ivo_duration_deg, log.fuel_mg, log.speed_rpm, "zoh")
    np.testing.assert_allclose(log.afr_sensor, y, rtol=0, atol=1e-9)
    # the event times follow the per-event periods 30 / speed
    np.testing.assert_allclose(np.diff(log.time_s), 30.0 / log.speed_rpm[:-1], rtol=1e-9)


def test_speed_ramp_on_the_engine_plant(tmp_path):
    out = tmp_path / "ramp.csv"
    assert main(["simulate", "--out", str(out), "plant=engine", "scenario=speed-ramp",
                 "scenarios.speed_ramp.ramp_cycles=40", "scenarios.speed_ramp.step_cycles=10"]) == 0
    log = read_event_log(out)
    assert log.meta["plant"] == "engine" and log.n_events == 160 and np.isfinite(log.afr_sensor).all()
    # the truth is each cylinder's air / fuel: the steps, not the speed, move it
    cyc = per_cycle(log.afr_cylinder)
    for i in range(4):
        seg = cyc[10 * i: 10 * (i + 1)]
        assert np.all(np.abs(seg / seg.mean(axis=0) - 1) < 0.03)  # 0.5 % charge scatter
    assert np.all(np.abs(log.afr_sensor / np.mean(log.afr_cylinder) - 1) < 0.1)


def test_identify_works_on_a_speed_ramp():
    """K and c from a noise-free ramp with valve steps (the event model, the delay known)."""
    from afrjax.workflows.identify import identify_log

    cfg = load_config(["scenario=speed-ramp", "scenarios.speed_ramp.ramp_cycles=32",
                       "scenarios.speed_ramp.step_cycles=8", "sensor.noise_std=0", "identify.generations=30",
                       "identify.population_size=32", "identify.n_seeds=1", "identify.progress=false", "identify.polish_steps=15",
                       "identify.rls=false"])
    log = simulate_log(cfg)
    params = identify_log(log, cfg, variant="model")
    np.testing.assert_allclose(params.K, np.asarray(true_params(cfg).K), atol=2e-3)
    np.testing.assert_allclose(params.c, list(cfg.mixing.c), atol=5e-3)


def _boosts(log, n_cyl=4):
    """Independent reconstruction of the q_step boosts: a cylinder's valve duration or fuel
    differs from its previous cycle's (speed ignored)."""
    q = np.zeros(log.n_events)
    for k in range(n_cyl, log.n_events):
        if (log.ivo_duration_deg[k] != log.ivo_duration_deg[k - n_cyl]
                or log.fuel_mg[k] != log.fuel_mg[k - n_cyl]):
            q[k] = 1.0
    return q


@pytest.mark.parametrize("steps", [False, True])
def test_q_step_fires_on_input_steps_not_on_speed(steps):
    """On a pure speed ramp the boost never fires (the filter equals q_step=0); on the
    ramp with valve steps it fires where the inputs step, as reconstructed by hand."""
    over = ["scenario=speed-ramp", "scenarios.speed_ramp.ramp_cycles=40", "scenarios.speed_ramp.step_cycles=10",
            "sensor.noise_std=0.02"]
    if not steps:
        over.append("scenarios.ivct_steps.ivo_step_offsets_deg=[[-6,6,-2,2]]")
    cfg = load_config(over)
    log = simulate_log(cfg)
    assert np.ptp(log.speed_rpm) > 1000
    s = cfg.sensor
    params = IdentifiedParams(np.asarray(cfg.mixing.c), np.asarray(true_params(cfg).K), s.time_constant_s,
                              math.nan, s.discretisation, None, delay_s=sensor_delay_s(cfg))
    ocfg = observer_settings_from_config(cfg)._replace(model="augmented")  # the q_step mechanism
    assert ocfg.q_step == 1.0
    est = estimate_log(log, params, ocfg, warn=False)
    q = _boosts(log)
    assert (q.sum() > 0) == steps
    if steps:
        assert set(np.flatnonzero(q) // 4) == {10, 20, 30}
    # the same filter by hand with the reconstructed boosts
    model = est.model
    init = initial_state(model, jnp.asarray(log.afr_sensor), n_cyl_of(model, "augmented"),
                         n_samples=ocfg.init_samples, p0=ocfg.p0)
    # seen floor(d_k) events later, in state floor(d_k) mod 4 (observer.estimate.step_variance)
    d = params.delay_events_at(120.0 / (log.speed_rpm * 4), log.phase_deg())
    q_state = np.zeros((log.n_events, 5))
    for k in np.flatnonzero(q):
        at = k + int(np.floor(d[k]))
        if at < log.n_events:
            q_state[at, int(np.floor(d[k])) % 4] += ocfg.q_step
    ref = kalman_filter(model, jnp.asarray(log.afr_sensor), jnp.arange(log.n_events, dtype=jnp.int32), init,
                        q_event=jnp.asarray(q_state), cov="diag")
    np.testing.assert_allclose(np.asarray(est.result.mean), np.asarray(ref.mean), rtol=0, atol=1e-9)
    off = estimate_log(log, params, ocfg._replace(q_step=0.0), warn=False)
    same = np.allclose(off.afr_est, est.afr_est, rtol=0, atol=1e-12)
    assert same != steps


# --- the reference engine's flow law -------------------------------------------------

def _engine(*overrides):
    from afrjax.workflows.models import engine_grid_from_config, engine_params_from_config

    cfg = load_config(["plant=engine", "engine.K=[0,0,0,0]", "reference.charge_scatter_std=0",
                       "sensor.noise_std=0", "reference.flow_exponent=1", "sensor.sample_phase_deg=0", *overrides])
    return cfg, engine_params_from_config(cfg, jnp.float64), engine_grid_from_config(cfg)


def _run(params, grid, air, fuel, speed, record_steps=False):
    import dataclasses

    from afrjax.plant.engine import CycleInputs, history_cycles_needed, simulate_engine

    n = air.shape[0]
    speed = np.full(n, float(speed))
    grid = dataclasses.replace(grid, history_cycles=history_cycles_needed(params, air + fuel, speed))
    inputs = CycleInputs(jnp.asarray(air), jnp.asarray(fuel), jnp.asarray(speed))
    return simulate_engine(params, inputs, key=jax.random.PRNGKey(0), grid=grid, record_steps=record_steps)


def _step_inputs(n=12, at=4):
    """An A/F step at constant exhaust mass (air + fuel = 376 mg per cylinder): the flow
    does not move, the composition does."""
    air, fuel = np.full((n, 4), 352.0), np.full((n, 4), 24.0)
    air[at:], fuel[at:] = 350.0, 26.0
    return air, fuel


@pytest.mark.parametrize("speed", [1600.0, 3200.0])
def test_sensor_delay_is_pipe_volume_over_flow(speed):
    """The step reaches the sensor after D = D_ref * Q_ref / Q, Q = 4 * 376 mg * n / 120:
    doubling the speed at the same mass per cycle halves the delay in seconds."""
    T, D_ref = 0.04, 0.0301
    cfg, params, grid = _engine("reference.blowdown_fraction=0", "reference.runner_delay_deg=[0,0,0,0]",
                                "reference.junction_time_constant_s=1e-5", f"reference.sensor_time_constant_s={T}",
                                f"reference.sensor_delay_s={D_ref}")
    air, fuel = _step_inputs()
    trace = _run(params, grid, air, fuel, speed)
    q_ref = float(params.flow_reference_mg_per_s)
    D = D_ref * q_ref / (4 * 376.0 * speed / 120.0)
    if speed == 3200.0:
        D_1600 = D_ref * q_ref / (4 * 376.0 * 1600.0 / 120.0)
        assert abs(D - D_1600 / 2) < 1e-15
    L0, L1 = 352.0 / 24.0, 350.0 / 26.0
    dt = 1.0 / (6.0 * speed)
    t = np.asarray(trace.time_s) - float(trace.time_s[16]) - D - 0.5 * dt
    expected = L0 + (L1 - L0) * np.where(t > 0, 1.0 - np.exp(-np.maximum(t, 0.0) / T), 0.0)
    np.testing.assert_allclose(trace.afr_sensor, expected, rtol=0, atol=1e-3 * abs(L1 - L0))


@pytest.mark.parametrize("speed, air", [(1600.0, 352.0), (3200.0, 352.0), (1600.0, 300.0)])
def test_junction_residence_time_is_volume_over_flow(speed, air):
    """In periodic steady state the junction holds tau * (inflow per second): its mean mass
    over a cycle divided by the exhaust mass flow is tau_ref * Q_ref / Q."""
    cfg, params, grid = _engine()
    air_c, fuel_c = np.full((6, 4), air), np.full((6, 4), 24.0)
    steps = _run(params, grid, air_c, fuel_c, speed, record_steps=True).steps
    flow = 4 * (air + 24.0) * speed / 120.0
    tau = float(params.junction_time_constant_s) * float(params.flow_reference_mg_per_s) / flow
    m = np.asarray(steps.mass_mg[-1])
    # the contents leave at m / tau: over a cycle that is what entered
    np.testing.assert_allclose(np.mean(m) / flow, tau, rtol=2e-3)


def test_the_paper_point_is_the_calibration():
    """At 1600 rpm, every cylinder at 220 deg and the default fuel the flow ratio is 1, the
    residence time 23 ms and the delay 2 events (37.5 ms): the engine equals the one with
    the flow law off (constant seconds) there, to rounding."""
    from afrjax.plant.engine import flow_ratio
    from afrjax.workflows.models import engine_params_from_config, fuel_mg_from_config

    cfg = load_config(["plant=engine"])
    params = engine_params_from_config(cfg, jnp.float64)
    air = np_stoich_fuel_mg(220.0, 1600.0) * 14.7 * (1 + np.asarray(cfg.engine.K))
    fuel = np.full(4, fuel_mg_from_config(cfg))
    assert abs(float(flow_ratio(params, air + fuel, 1600.0)) - 1.0) < 1e-6
    assert float(params.junction_time_constant_s) == 0.023
    np.testing.assert_allclose(float(params.sensor_delay_s), 2 * 120.0 / (1600.0 * 4), rtol=1e-12)
    _, on, grid = _engine("engine.K=[0.02,-0.03,0.04,-0.01]")
    _, off, _ = _engine("engine.K=[0.02,-0.03,0.04,-0.01]", "reference.flow_exponent=0")
    a = _run(on, grid, np.tile(air, (6, 1)), np.tile(fuel, (6, 1)), 1600.0)
    b = _run(off, grid, np.tile(air, (6, 1)), np.tile(fuel, (6, 1)), 1600.0)
    np.testing.assert_allclose(a.afr_sensor, b.afr_sensor, rtol=1e-6)


def test_the_balancing_follows_the_base():
    from afrjax.workflows.models import balance_problem_from_config

    pb = balance_problem_from_config(load_config(["engine.ivo_base_deg=190", "control.n_cycles=20"]))
    np.testing.assert_array_equal(np.asarray(pb.inputs.base_ivo_deg), 190.0)
    np.testing.assert_allclose(np.asarray(pb.inputs.base_fuel_mg), np_stoich_fuel_mg(190.0, 1600.0), rtol=1e-9)
    own = balance_problem_from_config(load_config(["engine.ivo_base_deg=190", "control.n_cycles=20",
                                                   "control.ivo_duration_deg=[221,222,223,224]"]))
    np.testing.assert_array_equal(np.asarray(own.inputs.base_ivo_deg), [221.0, 222.0, 223.0, 224.0])
