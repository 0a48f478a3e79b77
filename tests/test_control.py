"""Closed-loop balancing and imbalance diagnosis: the pieces against independent references,
the loop on the reference engine with noise, the valve controller around the air-flow peak,
the monitor on held-back seeds, gradient tuning, batching, the command and its errors.

Compiled functions are shared: the event-plant problems use one set of static settings
(``EVENT`` below, 60 cycles), the engine problem one (``control.n_cycles=150``).
"""
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.optimize import minimize

from afrjax.cli import main
from afrjax.config import load_config
from afrjax.control import (deviations, make_gains, project_sum_zero,
                            run_balance, run_batch, summarise)
from afrjax.control.diagnosis import (EngineSet, choose_threshold, diagnosis_study, draw_engines,
                                      engine_batch, engine_indices, imbalance_index)
from afrjax.workflows.models import balance_problem_from_config as balance_problem
from afrjax.workflows.models import diagnosis_settings_from_config, observer_params_from_config as observer_params
from afrjax.control.tuning import cost_function, tune_gains
from afrjax.errors import AfrjaxError, AfrjaxWarning
from afrjax.observer import FilterInit, cylinder_estimates, filter_step, kalman_filter, make_observer_model
from afrjax.observer.known_inputs import (KnownInputObserver, known_input_init,
                                          known_input_step)
from afrjax.plant.airflow import airflow_kg_h, event_period_s
from afrjax.plant.engine import simulate_plant
from afrjax.plant.event_model import EventInputs, make_params
from afrjax.plant.event_step import simulate_steps

from _reference import np_simulate

FO = (1, 3, 4, 2)
TS = float(event_period_s(1600.0, 4))
SPREAD = ["engine.injector_deviation=[0.03,-0.02,0.0,0.04]"]  # with engine.K = [2, -3, 4, -1] %
EVENT = ["plant=event", *SPREAD, "control.n_cycles=60"]
ENGINE = ["plant=engine", *SPREAD, "control.tap_cycles=60"]


def event_problem(*overrides):
    return balance_problem(load_config([*EVENT, *overrides]))


@pytest.fixture(scope="module")
def engine_problem():
    return balance_problem(load_config(ENGINE))


# --- the pieces ---------------------------------------------------------------------------

@pytest.mark.parametrize("disc, delay", [("zoh", 2.0), ("zoh", 2.37), ("tustin", 1.6), ("zoh", 0.0)])
def test_event_step_matches_the_numpy_loop(disc, delay):
    rng = np.random.default_rng(1)
    n = 40
    cyl = np.tile(np.asarray(FO) - 1, n // 4)
    ivo, fuel = rng.uniform(205, 235, n), 23.96 * (1 + 0.03 * rng.standard_normal(n))
    speed = np.linspace(1500.0, 1700.0, n)
    K, c, coeffs = [0.02, -0.03, 0.04, -0.01], [0.45, 0.3, 0.15, 0.07, 0.03], [-0.0000209, 0.00444, 0.31, 7.0848]
    params = make_params(K, c, 0.05, delay, coeffs)
    mix, y = simulate_steps(params, EventInputs(jnp.asarray(cyl), jnp.asarray(ivo), jnp.asarray(fuel),
                                                jnp.asarray(speed)), discretisation=disc)
    _, mix_ref, y_ref = np_simulate(K, c, 0.05, delay, coeffs, 1600.0, cyl, ivo, fuel, speed, disc)
    np.testing.assert_allclose(mix, mix_ref, rtol=1e-12)
    np.testing.assert_allclose(y, y_ref, rtol=1e-10)


def test_filter_step_scanned_is_the_kalman_filter():
    model = make_observer_model(make_params(np.zeros(4), [0.5, 0.3, 0.15, 0.05], 0.05, 2.3), TS, FO, q=1e-4)
    rng = np.random.default_rng(2)
    y = 14.7 + 0.3 * rng.standard_normal(48)
    y[[5, 17]] = np.nan
    init = FilterInit(jnp.full(5, 14.6), 0.5 * jnp.eye(5))
    ref = kalman_filter(model, y, jnp.zeros(48, jnp.int32), init, cov="full")

    def step(state, y_k):
        res = filter_step(model, state, y_k, 0)
        return res.state, (res.state.mean, res.state.cov)

    _, (mean, cov) = jax.lax.scan(step, init, jnp.asarray(y))
    np.testing.assert_allclose(mean, ref.mean, rtol=1e-13)
    np.testing.assert_allclose(cov, ref.cov, rtol=1e-10, atol=1e-15)


@jax.jit
def _known_input_run(obs, y, effect, level):
    """The known-input observer scanned over whole cycles (one compiled function)."""
    def cycle(state, xs):
        y_c, s_c = xs
        for q in range(4):
            state, _ = known_input_step(obs, state, y_c[q], s_c[q], q, TS, firing_order=FO)
        return state, state.filter.mean[:4]

    state = known_input_init(obs, level, y[0], 4)
    return jax.lax.scan(cycle, state, (y.reshape(-1, 4), effect.reshape(-1, 4)))[1]


def test_known_input_observer_at_base_commands_is_the_augmented_filter():
    """With no command changes it is the augmented cyclic filter, relabelled by cylinder."""
    ep = make_params(np.zeros(4), [0.45, 0.28, 0.14, 0.07, 0.04, 0.02], 0.05, 2.4)
    model = make_observer_model(ep, TS, FO, q=1e-5, r=4e-4, q_sensor=1e-6)
    obs = KnownInputObserver(ep, 1e-5, 4e-4, 1e-6, 0.7)
    rng = np.random.default_rng(3)
    y = 14.7 + 0.2 * rng.standard_normal(160)
    state = known_input_init(obs, 14.5, y[0], 4)
    ref = kalman_filter(model, y, jnp.zeros(160, jnp.int32), FilterInit(state.filter.mean, state.filter.cov))
    ref_est, _ = cylinder_estimates(ref.mean, jnp.asarray(np.tile(np.asarray(FO) - 1, 40)), FO)
    est = _known_input_run(obs, jnp.asarray(y), jnp.ones(160), 14.5)  # after each cycle
    np.testing.assert_allclose(est, ref_est[3::4], rtol=1e-11)


def test_known_input_observer_follows_changing_commands_where_the_cyclic_one_cannot():
    """Noise-free event model, durations changing every cycle: the base A/F is recovered;
    the cyclic augmented observer, told when the inputs change (q_step), is far off."""
    K, c, coeffs = np.array([0.02, -0.03, 0.04, -0.01]), [0.5, 0.3, 0.13, 0.07], [-0.0000209, 0.00444, 0.31, 7.0848]
    ep = make_params(K, c, 0.05, 2.0, coeffs)
    obs = KnownInputObserver(ep._replace(K=jnp.zeros(4)), 1e-10, 4e-4, 0.0, 100.0)
    rng = np.random.default_rng(4)
    n_cycles = 40
    ivo = rng.uniform(205, 235, (n_cycles, 4))  # phase order
    ivo[0] = 220.0
    fuel = np.full((n_cycles, 4), 23.96)
    cyl = np.tile(np.asarray(FO) - 1, n_cycles)
    _, _, y = np_simulate(K, c, 0.05, 2.0, coeffs, 1600.0, cyl, ivo.reshape(-1), fuel.reshape(-1),
                          np.full(4 * n_cycles, 1600.0), "zoh")
    ratio = np.asarray(airflow_kg_h(ivo, ep.airflow_coeffs)) / np.asarray(airflow_kg_h(220.0, ep.airflow_coeffs))
    base = _known_input_run(obs, jnp.asarray(y), jnp.asarray(ratio).reshape(-1), 14.7)
    kbar = 1e6 / 3600 * 120 / (1600 * 4)
    truth = kbar * np.asarray(airflow_kg_h(220.0, ep.airflow_coeffs)) * (1 + K) / 23.96
    np.testing.assert_allclose(base[-1], truth, rtol=1e-5)
    # the cyclic observer: per cylinder, its A/F of the latest cycle
    model = make_observer_model(ep, TS, FO, q=1e-10, r=4e-4)
    q_event = np.r_[np.zeros(4), 1.0 * (np.abs(np.diff(ivo.reshape(-1), 4)) > 0)]
    res = kalman_filter(model, y, jnp.zeros(len(y), jnp.int32), FilterInit(jnp.r_[jnp.full(4, 14.7), y[0]],
                        100.0 * jnp.eye(5)), q_event=q_event)
    est, _ = cylinder_estimates(res.mean, jnp.asarray(cyl), FO)
    latest = np.asarray(est[-1]) / ratio[-1][np.asarray([FO.index(i + 1) for i in range(4)])]
    assert np.max(np.abs(latest / truth - 1)) > 30 * np.max(np.abs(np.asarray(base[-1]) / truth - 1))


def test_projection_is_the_constrained_least_squares_point_and_differentiable():
    rng = np.random.default_rng(5)
    for _ in range(5):
        v = rng.normal(0, 0.1, 4)
        lo, hi = -rng.uniform(0.02, 0.1, 4), rng.uniform(0.02, 0.1, 4)
        x = np.asarray(project_sum_zero(jnp.asarray(v), jnp.asarray(lo), jnp.asarray(hi)))
        ref = minimize(lambda z: np.sum((z - v) ** 2), np.zeros(4), method="SLSQP",
                       bounds=list(zip(lo, hi)), constraints=[{"type": "eq", "fun": np.sum}],
                       options={"ftol": 1e-14, "maxiter": 500}).x
        np.testing.assert_allclose(x, ref, atol=1e-6)
        assert abs(x.sum()) < 1e-12 and np.all(x >= lo - 1e-15) and np.all(x <= hi + 1e-15)
        jac = np.asarray(jax.jacobian(project_sum_zero)(jnp.asarray(v), jnp.asarray(lo), jnp.asarray(hi)))
        eps = 1e-7
        fd = np.stack([(np.asarray(project_sum_zero(jnp.asarray(v + eps * e), jnp.asarray(lo), jnp.asarray(hi)))
                        - x) / eps for e in np.eye(4)], axis=1)
        np.testing.assert_allclose(jac, fd, atol=1e-5)


# --- the closed loop on the reference engine ---------------------------------------------

def test_zero_gains_give_the_open_loop_engine(engine_problem):
    pb = engine_problem
    key = jax.random.PRNGKey(11)
    trace = run_balance(pb, key, gains=make_gains(0.0, 0.0, 0.0))
    n = pb.settings.n_cycles
    phase = np.asarray(FO) - 1
    ref = simulate_plant(pb.plant_params, jnp.tile(pb.inputs.base_ivo_deg[phase], (n, 1)),
                          jnp.tile(pb.inputs.base_fuel_mg[phase], (n, 1)), jnp.full((n,), 1600.0), key,
                          grid=pb.settings.plant.grid)
    # the sensor noise is drawn in float32, as the plant draws it: its last bit may differ between
    # the two compiled programs (one ulp of 0.1 is 7.5e-9 A/F), the float64 physics may not
    np.testing.assert_allclose(np.asarray(trace.afr_sensor).reshape(-1), ref.afr_sensor, rtol=0, atol=5e-8)
    np.testing.assert_allclose(np.asarray(trace.afr_cylinder)[:, phase].reshape(-1), ref.afr_cylinder, rtol=1e-14)
    clean = simulate_plant(pb.plant_params._replace(noise_std=jnp.zeros(())), jnp.tile(pb.inputs.base_ivo_deg[phase], (n, 1)),
                           jnp.tile(pb.inputs.base_fuel_mg[phase], (n, 1)), jnp.full((n,), 1600.0), key,
                           grid=pb.settings.plant.grid)
    assert np.max(np.abs(np.asarray(trace.afr_sensor).reshape(-1) - clean.afr_sensor)) > 0.01  # the noise is in both


def test_engine_closed_loop_settles_within_half_a_percent_with_noise(engine_problem):
    pb = engine_problem
    assert float(pb.plant_params.noise_std) > 0 and float(pb.plant_params.charge_scatter_std) > 0
    traces = [run_balance(pb, k) for k in jax.random.split(jax.random.PRNGKey(0), 4)]  # one compiled loop
    trace = jax.tree_util.tree_map(lambda *x: np.stack(x), *traces)
    dev, _ = deviations(trace, 14.7)
    assert np.all(dev[:, 0] > 0.03)  # starts imbalanced by several %
    assert np.all(dev[:, -10:] <= 0.005)
    for t in traces:
        s = summarise(t, 14.7, settle_tol=0.005)
        assert math.isfinite(s.settling_cycles) and s.settling_cycles < pb.settings.n_cycles - 10
    corr = np.asarray(trace.correction)
    assert np.max(np.abs(corr.sum(axis=-1))) < 1e-12
    assert np.all(corr >= np.asarray(pb.limits.lower) - 1e-12) and np.all(corr <= np.asarray(pb.limits.upper) + 1e-12)
    assert np.max(np.abs(trace.lambda_correction)) <= float(pb.limits.lambda_limit)
    # every cylinder gets a correction against its own deviation (cyl. 3 lean, cyl. 4 rich)
    assert np.all(corr[:, -1, 2] > 0.02) and np.all(corr[:, -1, 3] < -0.02)


def test_limits_hold_under_a_large_fault():
    pb = event_problem("engine.injector_deviation=[0.0,0.0,0.4,0.0]", "control.limit=0.1")
    trace = run_balance(pb, jax.random.PRNGKey(1))
    corr = np.asarray(trace.correction)
    assert np.isclose(corr[-1, 2], -0.1, atol=1e-12)  # saturated: the limit, no wind-up beyond it
    assert np.all(np.abs(corr) <= 0.1 + 1e-12) and np.max(np.abs(corr.sum(axis=-1))) < 1e-12


# --- the valve controller around the air-flow peak ----------------------------------------

def test_valve_controller_balances_on_both_sides_of_the_peak_without_crossing_it():
    out = {}
    for base in (220.0, 140.0):
        pb = event_problem("control.actuator=valve", f"control.ivo_duration_deg=[{base},{base},{base},{base}]",
                           "sensor.noise_std=0")
        trace = run_balance(pb, jax.random.PRNGKey(2))
        dev, _ = deviations(trace, 14.7)
        assert dev[0] > 0.03 and dev[-1] < 0.002
        ivo = np.asarray(trace.ivo_duration_deg)
        side = 1.0 if base > pb.sides.peak_deg else -1.0
        assert np.all(side * (ivo - pb.sides.peak_deg) >= 5.0 - 1e-9)  # the margin from the peak
        air = np.asarray(airflow_kg_h(ivo, pb.inputs.airflow_coeffs)) / float(airflow_kg_h(base, pb.inputs.airflow_coeffs))
        np.testing.assert_allclose(air - 1.0, np.asarray(trace.correction), atol=1e-9)  # exact inversion
        out[base] = ivo[-1] - base
    # the same air corrections need opposite duration changes on the two sides of the peak
    assert np.all(np.sign(out[220.0]) == -np.sign(out[140.0]))
    assert abs(out[220.0][3]) > 1.0


def test_valve_controller_refuses_the_peak_and_saturates_at_its_side():
    with pytest.raises(AfrjaxError, match="does not cross it"):
        event_problem("control.actuator=valve", "control.ivo_duration_deg=[168,220,220,220]")
    pb = event_problem("control.actuator=valve", "control.ivo_duration_deg=[160,160,160,160]", "sensor.noise_std=0")
    trace = run_balance(pb, jax.random.PRNGKey(2))
    ivo = np.asarray(trace.ivo_duration_deg)
    assert np.all(ivo <= pb.sides.peak_deg - 5.0 + 1e-9)
    assert np.isclose(ivo[-1, 3], pb.sides.peak_deg - 5.0)  # cyl. 4 needs more air than its side gives
    assert np.isclose(trace.correction[-1, 3], pb.limits.upper[3])


# --- diagnosis ----------------------------------------------------------------------------

def test_imbalance_index_and_threshold_against_plain_numpy():
    rng = np.random.default_rng(6)
    afr = 14.7 * (1 + 0.05 * rng.standard_normal((3, 10, 4)))
    index, engine = imbalance_index(afr, 4)
    m = afr[:, -4:].mean(axis=1)
    ref = np.stack([m[:, i] / np.delete(m, i, axis=1).mean(axis=1) - 1 for i in range(4)], axis=1)
    np.testing.assert_allclose(index, ref, rtol=1e-13)
    np.testing.assert_allclose(engine, np.abs(ref).max(axis=1), rtol=1e-13)
    h, f = rng.uniform(0, 0.1, 50), rng.uniform(0.07, 0.3, 50)
    thr = choose_threshold(h, f)
    grid = np.linspace(0, 0.35, 3501)
    j = [np.mean(f > t) - np.mean(h > t) for t in grid]
    assert np.mean(f > thr) - np.mean(h > thr) >= max(j) - 1e-12


def test_diagnosis_separates_faulty_from_healthy_engines_on_held_back_seeds():
    cfg = load_config([*EVENT, "control.diagnosis.n_engines=16", "control.diagnosis.window_cycles=30"])
    report = diagnosis_study(balance_problem(cfg), diagnosis_settings_from_config(cfg), jax.random.PRNGKey(3)).report
    held = report["held_back"]
    assert report["threshold_from"] == "training seeds" and report["n_held_back_per_group"] == 8
    assert held["healthy"]["false_alarm_rate"] == 0.0
    for name in ("fault_20pct", "fault_30pct"):
        assert held[name]["detection_rate"] == 1.0 and held[name]["right_cylinder_rate"] == 1.0
    assert 0.05 < report["threshold"] < 0.15  # between healthy spreads and a 20 % injector


def test_diagnosis_index_sees_through_the_balancing():
    pb = event_problem()
    engines = draw_engines(jax.random.PRNGKey(4), 16, 4, k_spread=0.0, injector_spread=0.0, fault_size=0.25)
    off, _ = engine_indices(pb, engines, jax.random.PRNGKey(5), window_cycles=20)
    on, _ = engine_indices(pb, engines, jax.random.PRNGKey(5), window_cycles=20, balancing=True)
    expected = np.where(engines.fault > 0, 1 / 1.25 - 1, 1 / 0.75 - 1)  # A/F of the faulty cylinder vs the rest
    rows = np.arange(16)
    np.testing.assert_allclose(off[rows, engines.faulty_cylinder], expected, atol=0.01)
    np.testing.assert_allclose(on[rows, engines.faulty_cylinder], expected, atol=0.01)


# --- tuning, gradients and batching -------------------------------------------------------

def test_gradient_of_the_cost_matches_finite_differences_and_tuning_lowers_it():
    pb = event_problem("control.ki=0.1", "control.k_lambda=0.02")
    keys = jax.random.split(jax.random.PRNGKey(6), 2)
    cost = cost_function(pb, keys)
    _, g = cost.value_and_grad(pb.gains)
    eps = 1e-6
    for name in ("ki", "kp", "k_lambda"):
        plus = pb.gains._replace(**{name: getattr(pb.gains, name) + eps})
        minus = pb.gains._replace(**{name: getattr(pb.gains, name) - eps})
        fd = (float(cost.value(plus)) - float(cost.value(minus))) / (2 * eps)
        assert abs(float(getattr(g, name)) - fd) <= 1e-4 * abs(fd)
    res = tune_gains(pb, keys, steps=3, learning_rate=0.2, cost=cost)
    assert res.cost[-1] < 0.9 * res.cost[0] and np.all(np.diff(res.cost) < 0)
    assert float(res.gains.kp) == 0.0  # a gain at zero stays there


def test_vmap_over_engines_equals_a_loop():
    pb = event_problem()
    engines = draw_engines(jax.random.PRNGKey(7), 16, 4, k_spread=0.03, injector_spread=0.02)
    plant, axes = engine_batch(pb, engines)  # 16 engines: the diagnosis tests' compiled loop
    keys = jax.random.split(jax.random.PRNGKey(8), 16)
    batched = run_batch(pb, keys, plant_params=plant, plant_axes=axes)
    for b in (0, 7, 15):
        one_engine = EngineSet(*(x[b] for x in engines))
        one = run_balance(pb._replace(plant_params=engine_batch(pb, one_engine)[0]), keys[b])
        for f in ("afr_expected", "afr_est", "correction", "afr_sensor"):
            np.testing.assert_allclose(getattr(batched, f)[b], getattr(one, f), rtol=1e-12, atol=1e-14)


def test_tustin_observer_warns_that_the_alternating_pattern_cannot_be_balanced():
    with pytest.warns(AfrjaxWarning, match="alternating.*cannot correct"):
        balance_problem(load_config(["plant=event", "sensor.discretisation=tustin"]))


# --- the command and the config ------------------------------------------------------------

def test_balance_command_writes_a_run_folder_and_never_overwrites(tmp_path, capsys):
    out = tmp_path / "run"
    assert main(["balance", "--out", str(out), *EVENT]) == 0
    text = capsys.readouterr().out
    # before any correction, with equal valves, cylinder i runs at (1 + K_i) / (1 + dev_i) of the target
    cfg = load_config(EVENT)
    before = np.max(np.abs((1 + np.asarray(cfg.engine.K)) / (1 + np.asarray(cfg.engine.injector_deviation)) - 1))
    assert f"before {100 * before:.3f} %" in text and "settling time" in text
    assert {p.name for p in out.iterdir()} == {"config.yaml", "metrics.json", "trace.csv", "balance.png"}
    assert main(["balance", "--out", str(out), *EVENT]) == 2
    err = capsys.readouterr().err
    assert "exists" in err and len(err.strip().splitlines()) == 1
    assert main(["balance", "--out", str(tmp_path / "peak"), *EVENT, "control.actuator=valve",
                 "control.ivo_duration_deg=[172,220,220,220]"]) == 2
    err = capsys.readouterr().err
    assert "peak" in err and len(err.strip().splitlines()) == 1


@pytest.mark.parametrize("override, key", [
    ("control.actuator=throttle", "control.actuator"),
    ("control.ki=-0.1", "control.ki"),
    ("control.limit=1.5", "control.limit"),
    ("control.ivo_duration_deg=[220,220]", "control.ivo_duration_deg"),
    ("control.start_cycle=500", "control.start_cycle"),
    ("control.diagnosis.fault_sizes=[0.6]", "control.diagnosis.fault_sizes"),
    ("control.diagnosis.window_cycles=0", "control.diagnosis.window_cycles"),
])
def test_bad_control_config_is_one_line(override, key):
    with pytest.raises(AfrjaxError, match=key.replace(".", r"\.")) as exc:
        load_config([override])
    assert "\n" not in str(exc.value)


def test_float32_loop_follows_the_float64_one():
    pb = event_problem()
    f32 = lambda tree: jax.tree_util.tree_map(
        lambda x: jnp.asarray(x, jnp.float32) if jnp.issubdtype(jnp.asarray(x).dtype, jnp.floating) else x, tree)
    key = jax.random.PRNGKey(9)
    t64 = run_balance(pb, key)
    t32 = run_balance(pb._replace(plant_params=f32(pb.plant_params), observer=f32(pb.observer),
                                  gains=f32(pb.gains), limits=f32(pb.limits), inputs=f32(pb.inputs)), key)
    assert t32.afr_expected.dtype == jnp.float32 and np.all(np.isfinite(t32.afr_est))
    np.testing.assert_allclose(t32.afr_expected, t64.afr_expected, rtol=2e-4)
    np.testing.assert_allclose(t32.correction, t64.correction, atol=2e-4)
