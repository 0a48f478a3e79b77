"""The crank-angle reference engine (``plant=engine``): physics, references, batching, configs.

Compiled functions are shared: one module-level ``jit`` of the simulator and one small
shape (``N_CYCLES`` cycles on ``GRID``) for most tests.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from afrjax.cli import main
from afrjax.config import load_config
from afrjax.data.eventlog import read_event_log
from afrjax.workflows.scenarios import make_scenario, simulate_log
from afrjax.errors import AfrjaxError
from afrjax.plant.engine import EngineGrid, make_cycle_inputs, scenario_cycles, simulate_engine
from afrjax.workflows.models import effective_taps_from_config, engine_params_from_config
from afrjax.workflows.models import simulate_engine_plant_from_config as simulate_engine_plant

from _engine_reference import pulse_cdf as np_pulse_cdf
from _engine_reference import simulate_numpy

FO = (1, 3, 4, 2)
N_CYCLES = 8
GRID = EngineGrid(firing_order=FO, crank_step_deg=1.0, history_cycles=3, warmup_cycles=3, unroll=4)
_sim = jax.jit(simulate_engine, static_argnames=("grid", "record_steps"))
KEY = jax.random.PRNGKey(0)


def _params(*overrides, dtype=jnp.float64):
    """The engine of a config; sampled at the exhaust BDC unless the overrides say otherwise
    (the default, null, chooses the phase from the delay)."""
    return engine_params_from_config(load_config(["plant=engine", "sensor.sample_phase_deg=0", *overrides]), dtype)


def _random_inputs(params, seed=0, speed=None, dtype=jnp.float64):
    rng = np.random.default_rng(seed)
    ivo = rng.uniform(205.0, 235.0, (N_CYCLES, 4))
    fuel = 23.96 * (1.0 + 0.03 * rng.standard_normal((N_CYCLES, 4)))
    speed = np.full(N_CYCLES, 1600.0) if speed is None else np.asarray(speed, float)
    return make_cycle_inputs(params, jnp.asarray(ivo, dtype), jnp.asarray(fuel, dtype),
                             jnp.asarray(speed, dtype), key=jax.random.PRNGKey(seed + 1), firing_order=FO)


def _numpy(params, inputs):
    y, L = simulate_numpy(
        np.asarray(inputs.air_mg)[None], np.asarray(inputs.fuel_mg)[None], np.asarray(inputs.speed_rpm)[None],
        firing_order=FO, crank_step_deg=GRID.crank_step_deg, runner_delay_deg=np.asarray(params.runner_delay_deg),
        pulse=tuple(float(v) for v in params.pulse), junction_time_constant_s=float(params.junction_time_constant_s),
        sensor_time_constant_s=float(params.sensor_time_constant_s), sensor_delay_s=float(params.sensor_delay_s),
        sample_phase_deg=float(params.sample_phase_deg), warmup_cycles=GRID.warmup_cycles,
        flow_reference_mg_per_s=float(params.flow_reference_mg_per_s), flow_exponent=float(params.flow_exponent))
    return y[0], L[0]


# --- against the plain-numpy loop ------------------------------------------------------

def test_matches_numpy_loop_float64_with_speed_changes_and_asymmetry():
    params = _params("reference.runner_delay_deg=[55,20,35,5]", "sensor.sample_phase_deg=-25.5",
                     "reference.sensor_delay_s=0.0413", "reference.blowdown_start_deg=-50")
    speed = np.repeat([1600.0, 2600.0, 1100.0, 1600.0], 2)
    inputs = _random_inputs(params, seed=3, speed=speed)
    trace = _sim(params, inputs, key=KEY, grid=GRID)
    y, L = _numpy(params, inputs)
    np.testing.assert_allclose(trace.afr_sensor_clean, y, rtol=0, atol=1e-10)
    np.testing.assert_allclose(trace.afr_junction, L, rtol=0, atol=1e-10)
    np.testing.assert_allclose(trace.afr_cylinder, np.asarray(inputs.air_mg / inputs.fuel_mg).reshape(-1))
    # the sample times follow the per-cycle speeds: Ts = 120 / (n * n_cyl)
    np.testing.assert_allclose(np.diff(trace.time_s), np.repeat(30.0 / speed, 4)[:-1], rtol=1e-12)


def test_float32_is_close_to_float64():
    p64 = _params()
    inputs = _random_inputs(p64, seed=5)
    y64 = _sim(p64, inputs, key=KEY, grid=GRID).afr_sensor_clean
    p32 = _params(dtype=jnp.float32)
    in32 = type(inputs)(*(x.astype(jnp.float32) for x in inputs))
    y32 = _sim(p32, in32, key=KEY, grid=GRID).afr_sensor_clean
    assert y32.dtype == jnp.float32
    np.testing.assert_allclose(y32, y64, rtol=2e-5)


# --- physics ---------------------------------------------------------------------------

def test_equal_cylinders_give_a_flat_trace_at_their_afr():
    params = _params("engine.K=[0,0,0,0]", "reference.charge_scatter_std=0", "sensor.noise_std=0",
                     "reference.runner_delay_deg=[40,10,25,0]")
    ivo = jnp.full((N_CYCLES, 4), 221.0)
    inputs = make_cycle_inputs(params, ivo, jnp.full((N_CYCLES, 4), 24.5), jnp.full(N_CYCLES, 1600.0),
                               key=KEY, firing_order=FO)
    trace = _sim(params, inputs, key=KEY, grid=GRID)
    afr = float(inputs.air_mg[0, 0] / inputs.fuel_mg[0, 0])
    np.testing.assert_allclose(trace.afr_cylinder, afr, rtol=1e-14)
    np.testing.assert_allclose(trace.afr_junction, afr, rtol=1e-12)
    np.testing.assert_allclose(trace.afr_sensor, afr, rtol=1e-12)


def test_junction_conserves_fuel_and_air():
    params = _params("reference.runner_delay_deg=[50,10,30,20]", "sensor.sample_phase_deg=33")
    rng = np.random.default_rng(7)
    # constant per-cycle inputs (unequal cylinders): a periodic steady state
    air = jnp.asarray(np.tile(rng.uniform(300.0, 380.0, 4), (N_CYCLES, 1)))
    fuel = jnp.asarray(np.tile(rng.uniform(22.0, 26.0, 4), (N_CYCLES, 1)))
    inputs = type(_random_inputs(params))(air, fuel, jnp.full(N_CYCLES, 1600.0, jnp.float64))
    steps = _sim(params, inputs, key=KEY, grid=GRID, record_steps=True).steps
    dt = float(steps.dt_s[-1])
    # the residence time at this flow: volume / flow, tau_ref * Q_ref / Q (Q: exhaust mass * n / 120)
    flow = float(jnp.sum(air[0] + fuel[0])) * 1600.0 / 120.0
    tau = float(params.junction_time_constant_s) * (float(params.flow_reference_mg_per_s) / flow) ** float(
        params.flow_exponent)
    # what enters the junction per cycle is what the cylinders exhausted
    np.testing.assert_allclose(steps.inflow_mg[-1].sum(), float(jnp.sum(air[0] + fuel[0])), rtol=1e-12)
    np.testing.assert_allclose(steps.inflow_fuel_mg[-1].sum(), float(jnp.sum(fuel[0])), rtol=1e-12)
    # what leaves (the integral of contents / tau, trapezoid on the steps) is the same
    for contents, injected in ((steps.mass_mg, air[0] + fuel[0]), (steps.fuel_mass_mg, fuel[0])):
        c = np.concatenate([[contents[-2, -1]], contents[-1]])
        out = np.sum(0.5 * (c[1:] + c[:-1])) * dt / tau
        np.testing.assert_allclose(out, float(jnp.sum(injected)), rtol=1e-4)
    # air and fuel leave at the cylinders' overall A/F
    out_air = np.sum(steps.mass_mg[-1] - steps.fuel_mass_mg[-1])
    np.testing.assert_allclose(out_air / np.sum(steps.fuel_mass_mg[-1]), float(jnp.sum(air) / jnp.sum(fuel)),
                               rtol=1e-3)


def test_pulses_enter_the_junction_as_their_crank_angle_cdf():
    params = _params("reference.runner_delay_deg=[50,10,30,20]", "sensor.sample_phase_deg=-60")
    inputs = _random_inputs(params, seed=11)
    steps = _sim(params, inputs, key=KEY, grid=GRID, record_steps=True).steps
    # numpy: the fuel of every cycle (warm-up copies included) spread by the pulse CDF
    # over each logged window's crank angles
    fuel = np.asarray(inputs.fuel_mg)
    fuel_x = np.concatenate([np.repeat(fuel[:1], GRID.warmup_cycles + 1, 0), fuel, fuel[-1:]])
    pulse = tuple(float(v) for v in params.pulse)
    runner = np.asarray(params.runner_delay_deg)[np.asarray(FO) - 1]
    per_window = np.zeros(N_CYCLES)
    for w in range(N_CYCLES):
        lo = 720.0 * w - 60.0
        for cx in range(fuel_x.shape[0]):
            c = cx - GRID.warmup_cycles - 1
            for p in range(4):
                pos = 720.0 * c + 180.0 * p + runner[p]
                frac = np_pulse_cdf(lo + 720.0 - pos, *pulse) - np_pulse_cdf(lo - pos, *pulse)
                per_window[w] += frac * fuel_x[cx, p]
    np.testing.assert_allclose(np.asarray(steps.inflow_fuel_mg).sum(axis=1), per_window, rtol=1e-12)


def test_sensor_step_response_is_the_delayed_first_order_lag():
    # non-overlapping displacement-only pulses and an almost empty junction: the gas
    # composition at the junction steps when the first richer cycle's gas arrives
    T, D = 0.04, 0.0301
    params = _params("reference.blowdown_fraction=0", "reference.runner_delay_deg=[0,0,0,0]",
                     "reference.junction_time_constant_s=1e-5", "reference.charge_scatter_std=0",
                     "engine.K=[0,0,0,0]", f"reference.sensor_time_constant_s={T}",
                     f"reference.sensor_delay_s={D}", "sensor.noise_std=0",
                     "reference.flow_exponent=0")  # a delay constant in seconds across the step
    fuel = np.full((N_CYCLES, 4), 24.0)
    fuel[2:] *= 1.1  # the step: from event 8 on
    inputs = make_cycle_inputs(params, jnp.full((N_CYCLES, 4), 220.0), jnp.asarray(fuel),
                               jnp.full(N_CYCLES, 1600.0), key=KEY, firing_order=FO)
    trace = _sim(params, inputs, key=KEY, grid=GRID)
    L0, L1 = np.asarray(trace.afr_cylinder)[[0, -1]]
    t0 = float(trace.time_s[8])
    dt = 1.0 / (6.0 * 1600.0)
    # the junction signal changes linearly over one step; for t after it its lag response
    # is the step response delayed by half a step, up to O((dt / T)^2)
    t = np.asarray(trace.time_s) - t0 - D - 0.5 * dt
    expected = L0 + (L1 - L0) * np.where(t > 0, 1.0 - np.exp(-np.maximum(t, 0.0) / T), 0.0)
    np.testing.assert_allclose(trace.afr_sensor, expected, rtol=0, atol=1e-4 * abs(L1 - L0))
    assert np.ptp(np.asarray(trace.afr_sensor)[:10]) < 1e-9  # before the delay has passed


def test_sensor_offset_drift_and_noise():
    params = _params("reference.sensor_offset_afr=0.3", "reference.sensor_drift_afr_per_s=0.5",
                     "sensor.noise_std=0.02")
    inputs = _random_inputs(params, seed=2)
    tr = _sim(params, inputs, key=KEY, grid=GRID)
    resid = np.asarray(tr.afr_sensor - tr.afr_sensor_clean - 0.3 - 0.5 * tr.time_s)
    assert 0.01 < resid.std() < 0.03 and abs(resid.mean()) < 0.01
    tr2 = _sim(params._replace(noise_std=jnp.zeros((), jnp.float64)), inputs, key=KEY, grid=GRID)
    np.testing.assert_allclose(tr2.afr_sensor, tr.afr_sensor_clean + 0.3 + 0.5 * tr.time_s, rtol=1e-14)


# --- effective event-level taps ----------------------------------------------------------

@pytest.fixture(scope="module")
def tap_fits():
    # the taps' structure at one flow: the flow law off (under it, durations drawn anew every
    # cycle make the junction and the delay change from cycle to cycle, tested below)
    fit = lambda *o, **kw: effective_taps_from_config(load_config(["plant=engine", "reference.flow_exponent=0", *o]),
                                                      n_cycles=150, **kw)
    return {"default": fit(),
            "symmetric": fit("engine.K=[0,0,0,0]", per_phase=True),
            "asymmetric": fit("engine.K=[0,0,0,0]", "reference.runner_delay_deg=[50,20,20,50]", per_phase=True)}


def test_effective_taps_decay_and_sum_to_one(tap_fits):
    c = tap_fits["default"].c
    assert np.all(np.diff(c) < 0) and np.all(c > 0)
    assert abs(c.sum() - 1.0) < 0.01
    assert 0.35 < c[0] < 0.65 and 0.3 < c[2] / c[1] < 0.7  # like the paper's Table 2
    assert tap_fits["default"].rms_residual < 0.05


def test_asymmetric_manifold_gives_phase_dependent_mixing(tap_fits):
    spread = lambda f: np.max(np.ptp(f.c, axis=0))
    assert spread(tap_fits["symmetric"]) < 0.01
    assert spread(tap_fits["asymmetric"]) > 0.02
    assert spread(tap_fits["asymmetric"]) > 4 * spread(tap_fits["symmetric"])


# --- batching and reproducibility --------------------------------------------------------

def test_vmap_over_scenarios_and_engines_equals_a_loop():
    base = _params()
    taus = jnp.asarray([0.015, 0.023, 0.03])
    params = [base._replace(junction_time_constant_s=t) for t in taus]
    inputs = [_random_inputs(base, seed=s) for s in range(3)]
    keys = jax.random.split(KEY, 3)
    stack = lambda xs: jax.tree_util.tree_map(lambda *a: jnp.stack(a), *xs)
    batched = jax.jit(jax.vmap(lambda p, i, k: simulate_engine(p, i, key=k, grid=GRID)))(
        stack(params), stack(inputs), keys)
    for b in range(3):
        one = _sim(params[b], inputs[b], key=keys[b], grid=GRID)
        np.testing.assert_allclose(batched.afr_sensor[b], one.afr_sensor, rtol=1e-12)
        np.testing.assert_allclose(batched.afr_junction[b], one.afr_junction, rtol=1e-12)


SMALL = ["plant=engine", "scenario=identification", "scenarios.identification.n_sets=3",
         "scenarios.identification.set_cycles=5"]


def test_seeds_reproduce_bit_for_bit():
    cfg = load_config(SMALL)
    scenario = make_scenario(cfg, jax.random.PRNGKey(4))
    a = simulate_engine_plant(cfg, scenario, jax.random.PRNGKey(9))
    b = simulate_engine_plant(cfg, scenario, jax.random.PRNGKey(9))
    c = simulate_engine_plant(cfg, scenario, jax.random.PRNGKey(10))
    assert all(x.dtype == np.float64 and x.shape == (60,) for x in a)
    assert np.array_equal(a[0], b[0]) and np.array_equal(a[1], b[1])
    assert not np.array_equal(a[1], c[1]) and not np.array_equal(a[0], c[0])  # scatter and noise
    log1, log2 = simulate_log(cfg), simulate_log(cfg)
    assert np.array_equal(log1.afr_sensor, log2.afr_sensor)


def test_scenario_cycles_rotates_and_completes_cycles():
    cyl = np.array([4, 2, 1, 3, 4, 2, 1])
    fo, ivo, fuel, speed = scenario_cycles(FO, cyl, np.arange(7.0), np.arange(7.0) + 20, np.full(7, 1600.0))
    assert fo == (4, 2, 1, 3) and ivo.shape == (2, 4)
    np.testing.assert_array_equal(ivo[1], [4.0, 5.0, 6.0, 3.0])
    with pytest.raises(AfrjaxError, match="event 3: cylinder 4 breaks the firing order"):
        scenario_cycles(FO, np.array([1, 3, 4, 4]), *[np.ones(4)] * 3)


# --- the command line and configs --------------------------------------------------------

def test_cli_writes_a_valid_engine_log(tmp_path):
    out = tmp_path / "log.csv"
    assert main(["simulate", "--out", str(out), *SMALL]) == 0
    log = read_event_log(out)
    assert log.meta["plant"] == "engine" and log.n_events == 60
    assert log.set is not None and len(np.unique(log.set)) == 3
    assert np.isfinite(log.afr_sensor).all() and np.isfinite(log.afr_cylinder).all()
    assert np.abs(log.afr_sensor - log.afr_sensor.mean()).max() < 3.0


@pytest.mark.parametrize("override, pattern", [
    ("reference.crank_step_deg=7", "reference.crank_step_deg must divide 180"),
    ("reference.crank_step_deg=-1", "reference.crank_step_deg must be positive"),
    ("reference.junction_time_constant_s=-0.01", "reference.junction_time_constant_s must be positive"),
    ("reference.sensor_time_constant_s=-0.05", "reference.sensor_time_constant_s must be positive"),
    ("reference.sensor_delay_s=-0.01", "reference.sensor_delay_s must be non-negative"),
    ("reference.sensor_delay_s=100", "must be shorter than the log"),
    ("reference.runner_delay_deg=[10,20]", "reference.runner_delay_deg must have 4 entries"),
    ("reference.runner_delay_deg=[10,20,30,200]", r"entries must lie in \[0, 180\]"),
    ("reference.blowdown_end_deg=-50", "reference.blowdown_start_deg/blowdown_end_deg must satisfy"),
    ("reference.blowdown_fraction=1.5", "reference.blowdown_fraction must lie in"),
    ("sensor.sample_phase_deg=200", "sensor.sample_phase_deg must lie in"),
    ("reference.charge_scatter_std=-0.1", "reference.charge_scatter_std must lie in"),
    ("reference.warmup_cycles=0", "reference.warmup_cycles must be at least 1"),
])
def test_bad_reference_config_is_a_one_line_error(override, pattern):
    with pytest.raises(AfrjaxError, match=pattern) as info:
        load_config(["plant=engine", override])
    assert "\n" not in str(info.value)


def test_cli_bad_engine_config_is_one_line(tmp_path, capsys):
    out = tmp_path / "x.csv"
    assert main(["simulate", "--out", str(out), "plant=engine", "reference.crank_step_deg=7"]) == 2
    err = capsys.readouterr().err.strip()
    assert "must divide 180" in err and len(err.splitlines()) == 1 and not out.exists()
