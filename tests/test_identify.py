"""Identification: objective, DE through evosax, batching and sharding, polish, RLS, sensor
step, identifiability and ``afrjax identify``.

References are independent: a plain numpy loop of the event model, numpy least squares,
finite differences, and the closed-form structure of the model (the Tustin zero at z = -1,
the rank of steady-state data). Compiled functions are shared: the DE settings below are
used by every test that runs the steady objective, so it compiles once per batch shape.
"""
from __future__ import annotations

import json
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from afrjax.config import load_config
from afrjax.workflows.scenarios import simulate_log, true_params
from afrjax.errors import AfrjaxError
from afrjax.identify import (DESettings, ObjectiveSpec, SpaceLayout, analyse, batch_keys,
                             batch_mesh, describe_combination, fitness, from_params,
                             identify_c_phase,
                             jacobian_batch, make_space, phase_regressors, rls, rls_final_state,
                             rls_regression, run_de,
                             sensor_filter, stack_data, steady_data, to_params,
                             transient_data, unit_fitness)
from afrjax.identify.sampler import distinct_indices
from afrjax.identify.search import Problem
from afrjax.plant.event_model import make_params, simulate
from afrjax.workflows.identify import identify_from_config as identify
from afrjax.workflows.identify import identify_many_from_config as identify_many
from afrjax.workflows.identify import sensor_step_from_config as identify_sensor_step

FAST = ["identify.population_size=24", "identify.generations=40", "identify.chunk_generations=20",
        "identify.n_seeds=2", "identify.progress=false", "identify.polish_steps=25"]


def cfg_of(*overrides):
    """Sampled at the exhaust BDC, so a fractional delay in events stays fractional (the
    identification of c and a fractional delay is what these tests are about)."""
    return load_config([*FAST, "sensor.sample_phase_deg=0", *overrides])


@pytest.fixture(scope="module")
def logs():
    out = {}
    out["zoh"] = simulate_log(cfg_of("sensor.noise_std=0"))
    out["zoh_noise"] = simulate_log(cfg_of("sensor.noise_std=0.01", "seed=3"))
    out["tustin"] = simulate_log(cfg_of("sensor.noise_std=0", "sensor.discretisation=tustin"))
    small = ["sensor.noise_std=0", "scenarios.identification.n_sets=12",
             "scenarios.identification.set_cycles=10"]
    out["small"] = simulate_log(cfg_of(*small, "sensor.delay_events=2.3"))
    out["small_zoh"] = simulate_log(cfg_of(*small))
    out["ref"] = simulate_log(cfg_of("sensor.noise_std=0.05", "scenarios.identification.n_sets=6",
                                     "sensor.delay_events=2.3"))
    return out


# --- a plain numpy event model (the reference) ---------------------------------------

def np_sensor(K, c, T, d, log, discretisation, n_pre_cycles=200):
    """Sensor reading at every event, from a numpy loop over events with a long periodic
    run-in on the first cycle's inputs."""
    coeffs = np.array([-0.0000209, 0.00444, 0.31, 7.0848])
    n_cyl = 4
    cyl = np.asarray(log.cylinder) - 1
    speed = np.asarray(log.speed_rpm, float)
    ivo = np.asarray(log.ivo_duration_deg, float)
    flow = np.polyval(coeffs, ivo) * speed / 1600.0
    kbar = 1e6 / 3600.0 * 120.0 / (speed * n_cyl)
    L = kbar * (1.0 + np.asarray(K)[cyl]) * flow / np.asarray(log.fuel_mg, float)
    n_pre = n_pre_cycles * n_cyl
    Lx = np.concatenate([np.tile(L[:n_cyl], n_pre_cycles), L])
    n = len(Lx)
    mix = np.array([sum(c[j] * Lx[max(k - j, 0)] for j in range(len(c))) for k in range(n)])
    ts = 120.0 / (speed[0] * n_cyl)
    return np_delayed_lag(mix, T, d, discretisation, ts, mix[0])[n_pre:]


def np_delayed_lag(x, T, d, disc, ts, y0):
    """The discrete sensor (delay ``d`` interpolated, then the lag) over the sequence ``x``
    as a plain loop; before ``x[0]`` the input is held at ``x[0]``, the output starts at ``y0``."""
    i, f = int(np.floor(d)), d - np.floor(d)
    u = lambda k: (1 - f) * x[max(k - i, 0)] + f * x[max(k - i - 1, 0)]  # u(k - d)
    y, prev = np.empty(len(x)), y0
    for k in range(len(x)):
        if disc == "zoh":
            a = math.exp(-ts / T)
            prev = a * prev + (1 - a) * u(k - 1)
        else:
            a, b = (2 * T - ts) / (2 * T + ts), ts / (2 * T + ts)
            prev = a * prev + b * (u(k) + u(k - 1))
        y[k] = prev
    return y


def np_settled_mask(log, settle_fraction):
    mask = np.zeros(log.n_events, bool)
    sets = np.asarray(log.set)
    for s in np.unique(sets):
        idx = np.nonzero(sets == s)[0]
        skip = int(np.ceil(settle_fraction * len(idx)))
        mask[idx[skip:]] = True
    return mask & ~np.isnan(log.afr_sensor)


PERTURBED = dict(K=[0.03, -0.02, 0.035, -0.015], c=[0.45, 0.3, 0.15, 0.1], T=0.06, d=2.4)


def _with_nan(log):
    y = log.afr_sensor.copy()
    y[[7, 100, 101, 250]] = np.nan
    return log.with_sensor(y)


@pytest.mark.parametrize("discretisation", ["zoh", "tustin"])
def test_steady_objective_matches_numpy_reference(logs, discretisation):
    log = _with_nan(logs["ref"])  # sets of 30 cycles: settled after the first half
    p = PERTURBED
    params = make_params(p["K"], p["c"], p["T"], p["d"])
    data, info = steady_data(log, settle_fraction=0.5)
    y_ref = np_sensor(p["K"], p["c"], p["T"], p["d"], log, discretisation)
    mask = np_settled_mask(log, 0.5)
    f_ref = 100 * np.sqrt(np.mean((log.afr_sensor[mask] - y_ref[mask]) ** 2))
    f = float(fitness(params, data, ObjectiveSpec("steady", discretisation)))
    assert info.n_samples == mask.sum()
    assert f == pytest.approx(f_ref, rel=1e-8)


def _awkward_sets(log):
    """``log`` with sets a loop has to get right: a NaN sample, a set too short to settle,
    set ids that come back (each run its own set), a set starting mid-cycle, a fuel step
    inside a set and an air charge instead of valve durations (varying within a set by
    less and by more than its tolerance)."""
    from dataclasses import replace

    y = log.afr_sensor.copy()
    y[[3, 7, 100, 101, 250]] = np.nan
    s = np.asarray(log.set).copy()
    s[120:126] = 99  # six events: nothing settled -> left out
    s[126:243] = 7  # a set starting mid-cycle
    s[243:360] = 0  # the id of the first set again
    fuel = log.fuel_mg.copy()
    fuel[300:330] *= 1.02  # a step inside the set: not steady
    emvt = replace(log, afr_sensor=y, set=s, fuel_mg=fuel)
    air = log.fuel_mg * 14.6
    air[400:420] *= 1.01  # within the charge's step tolerance (2 %): steady
    air[500:520] *= 1.03  # beyond it: not steady
    return {"emvt": emvt, "charge": replace(emvt, ivo_duration_deg=None, air_mg=air)}


@pytest.mark.parametrize("settle_fraction", [0.0, 0.3, 0.5, 0.9])
def test_steady_sets_match_a_loop_over_sets_and_events(logs, settle_fraction):
    from _reference import np_steady_sets

    for name, log in _awkward_sets(logs["ref"]).items():
        data, info = steady_data(log, settle_fraction=settle_fraction)
        ref = np_steady_sets(log, settle_fraction)
        assert info.set_ids == tuple(ref["ids"]) and len(ref["ids"]) >= 5, name
        assert info.settle_events == tuple(ref["skips"])
        assert info.window_events == tuple(n - k for n, k in zip(ref["lengths"], ref["skips"]))
        assert info.min_set_events == min(ref["lengths"])
        np.testing.assert_allclose(info.jump_afr, ref["jump"], rtol=1e-12)
        np.testing.assert_allclose(np.asarray(data.afr_mean), ref["mean"], rtol=1e-12)
        np.testing.assert_array_equal(np.asarray(data.count), ref["count"])
        assert float(data.scatter) == pytest.approx(ref["scatter"], rel=1e-10)
        assert int(data.n_samples) == info.n_samples == int(np.sum(ref["count"]))
        ci = data.cycle_inputs
        load = ci.ivo_duration_deg if name == "emvt" else ci.air_mg
        assert (ci.air_mg if name == "emvt" else ci.ivo_duration_deg) is None
        np.testing.assert_array_equal(np.asarray(ci.cylinder), [r[0] for r in ref["inputs"]])
        for got, i in ((load, 1), (ci.fuel_mg, 2), (ci.speed_rpm, 3)):
            np.testing.assert_allclose(np.asarray(got), [r[i] for r in ref["inputs"]], rtol=1e-12)
        spread = [v for v in ref["spread"] if v > 1e-6]
        assert (len(info.warnings) == 1) == bool(spread)
        if spread:
            assert f"{len(spread)} set(s) are not steady" in info.warnings[0]
            assert f"{max(spread):.2g} relative" in info.warnings[0]


def test_simulate_objective_matches_numpy_reference(logs):
    log = _with_nan(logs["ref"])
    p = PERTURBED
    params = make_params(p["K"], p["c"], p["T"], p["d"])
    data, info = transient_data(log)
    y_ref = np_sensor(p["K"], p["c"], p["T"], p["d"], log, "zoh")
    ok = ~np.isnan(log.afr_sensor)
    f_ref = 100 * np.sqrt(np.mean((log.afr_sensor[ok] - y_ref[ok]) ** 2))
    assert float(fitness(params, data, ObjectiveSpec("simulate", "zoh"))) == pytest.approx(f_ref, rel=1e-9)


@pytest.mark.parametrize("kind", ["steady", "simulate"])
def test_objective_gradient_matches_finite_differences(logs, kind):
    log = logs["small"]
    layout = SpaceLayout(fit_sensor=True)
    space = make_space(layout)
    data = steady_data(log)[0] if kind == "steady" else transient_data(log)[0]
    spec = ObjectiveSpec(kind, "zoh")
    f = jax.jit(lambda u: unit_fitness(u, space, data, layout=layout, spec=spec))
    u = jnp.asarray(np.random.default_rng(1).uniform(0.2, 0.8, layout.dim))
    u = u.at[-1].set(0.41)  # delay 2.46 events: inside one interpolation interval
    g = np.asarray(jax.grad(lambda v: f(v))(u))
    h = 1e-6
    fd = np.array([(f(u.at[i].add(h)) - f(u.at[i].add(-h))) / (2 * h) for i in range(layout.dim)])
    np.testing.assert_allclose(g, fd, rtol=1e-5, atol=1e-7)


def test_objective_float32_close_to_float64(logs):
    log = logs["small"]
    p = PERTURBED
    spec = ObjectiveSpec("steady", "zoh")
    f64 = float(fitness(make_params(p["K"], p["c"], p["T"], p["d"]), steady_data(log)[0], spec))
    d32, _ = steady_data(log, dtype=jnp.float32)
    p32 = make_params(p["K"], p["c"], p["T"], p["d"], dtype=jnp.float32)
    f32 = fitness(p32, d32, spec)
    assert f32.dtype == jnp.float32
    assert float(f32) == pytest.approx(f64, rel=1e-4)


def test_space_maps_onto_the_simplex_and_back():
    layout = SpaceLayout(fit_sensor=True)
    space = make_space(layout, K_bounds=(-0.1, 0.15), time_constant_bounds_s=(0.01, 0.2),
                       delay_bounds_events=(0.5, 4.0))
    u = jnp.asarray(np.random.default_rng(0).uniform(0, 1, (200, layout.dim)))
    to = jax.jit(jax.vmap(lambda v: to_params(layout, space, v)))
    back = jax.jit(jax.vmap(lambda p: from_params(layout, space, p)))
    p = to(u)
    np.testing.assert_allclose(np.sum(p.c, axis=1), 1.0, atol=1e-12)
    assert np.all(np.asarray(p.c) >= 0)
    assert np.all((p.K >= -0.1) & (p.K <= 0.15))
    assert np.all((p.time_constant_s >= 0.01) & (p.time_constant_s <= 0.2))
    assert np.all((p.delay_events >= 0.5) & (p.delay_events <= 4.0))
    np.testing.assert_allclose(back(p), u, atol=1e-10)


@pytest.mark.parametrize("fit_sensor", [False, True])
def test_a_batch_of_points_maps_to_parameters_on_the_host_as_the_vmapped_jax_map_does(fit_sensor):
    """``to_params`` and ``natural_vector`` on a batch of host values (numpy, leading axis B,
    every field of the space batched: what identify_data maps its seeds' points with) equal
    the JAX functions vmapped over the batch, to rounding; numpy in, numpy out."""
    from afrjax.identify.space import natural_vector

    layout = SpaceLayout(fit_sensor=fit_sensor)
    space = make_space(layout, K_bounds=(-0.1, 0.15), time_constant_bounds_s=(0.01, 0.2),
                       delay_bounds_events=(0.5, 4.0))
    B = 12
    u = np.random.default_rng(3).uniform(0, 1, (B, layout.dim))
    spaces = jax.tree.map(lambda x: np.repeat(np.asarray(x)[None], B, axis=0), space)
    host = to_params(layout, spaces, u)
    nat = natural_vector(layout, host)
    ref = jax.vmap(lambda uu, sp: to_params(layout, sp, uu))(jnp.asarray(u), jax.tree.map(jnp.asarray, spaces))
    ref_nat = jax.vmap(lambda p: natural_vector(layout, p))(ref)
    for got, want in zip(jax.tree.leaves((host, nat)), jax.tree.leaves((ref, ref_nat))):
        assert isinstance(got, np.ndarray) and got.shape == want.shape
        np.testing.assert_allclose(got, want, rtol=1e-14, atol=1e-16)
    np.testing.assert_allclose(nat[:, :4], u[:, :4] * 0.25 - 0.1, rtol=1e-14)  # K, from its bounds


def test_padding_does_not_change_the_fitness(logs):
    big, small = logs["zoh"], logs["small"]
    p = make_params(*PERTURBED.values())
    spec = ObjectiveSpec("steady", "zoh")
    d_big, d_small = steady_data(big)[0], steady_data(small)[0]
    f = jax.jit(jax.vmap(lambda d: fitness(p, d, spec)))(stack_data([d_small, d_big]))
    np.testing.assert_allclose(f, [fitness(p, d_small, spec), fitness(p, d_big, spec)], rtol=1e-12)
    # transient logs: padded at the end with weight 0 (the model is causal)
    t_big, t_small = transient_data(big)[0], transient_data(small)[0]
    st = stack_data([t_small, t_big])
    n = small.n_events
    assert st.afr_sensor.shape == (2, big.n_events)
    np.testing.assert_array_equal(st.weight[0, n:], 0.0)
    np.testing.assert_array_equal(st.weight[0, :n], t_small.weight)
    np.testing.assert_array_equal(st.inputs.fuel_mg[0, n:], small.fuel_mg[-1])
    assert float(st.n_samples[0]) == float(t_small.n_samples)


# --- DE mechanics on a toy fitness (one compiled DE for all of them) ------------------

def toy_fitness(u, d):
    """Squared distance to ``d[0]``; NaN where ``u[0] < d[1]`` (a failing region)."""
    target, nan_below = d
    f = jnp.sum((u - target) ** 2)
    return jnp.where(u[0] < nan_below, jnp.nan, f)


TOY = DESettings(population_size=8, generations=7, chunk_generations=3, strategy="best1",
                 differential_weight=1.2, crossover_rate=0.9)
TOY_DIM = 3


def toy_data(targets, nan_below, n_seeds):
    t = np.repeat(np.asarray(targets, float), n_seeds, axis=0)
    return (t, np.repeat(np.asarray(nan_below, float), n_seeds))


@pytest.fixture(scope="module")
def toy_batch():
    targets = [[0.2, 0.7, 0.5], [0.9, 0.1, 0.3], [2.0, -1.0, 0.5], [0.3, 0.3, 0.3]]
    nan_below = [-1.0, -1.0, -1.0, 0.6]
    data = toy_data(targets, nan_below, 8)
    keys = np.asarray(batch_keys(jax.random.PRNGKey(7), 4, 8))
    return keys, data, run_de(toy_fitness, keys, data, TOY_DIM, TOY)


def test_clipping_keeps_every_candidate_in_the_box(toy_batch):
    _, _, res = toy_batch
    assert np.all((res.population >= 0) & (res.population <= 1))
    # data set 2 has its optimum outside the box: the best sits on the clipped corner
    best = res.best_u[16:24]
    assert np.all(res.best_fitness[16:24] <= np.sum((np.array([1.0, 0.0, 0.5]) - [2, -1, 0.5]) ** 2) + 0.5)
    assert np.max(best[:, 0]) == 1.0 and np.min(best[:, 1]) == 0.0


def test_the_progress_bar_shows_only_once_a_run_has_taken_its_delay(toy_batch, monkeypatch, capsys):
    """``progress``: the bar appears (on stderr) once the run has taken ``PROGRESS_DELAY_S``,
    counting the generations done before it, and not at all for a run that ends first; the
    result is the same either way."""
    import importlib

    evolution = importlib.import_module("afrjax.identify.evolution")
    keys, data, ref = toy_batch
    for delay, shown in ((0.0, True), (1e9, False)):
        monkeypatch.setattr(evolution, "PROGRESS_DELAY_S", delay)
        capsys.readouterr()
        res = run_de(toy_fitness, keys, data, TOY_DIM, TOY, progress=True, desc="toy DE")
        err = capsys.readouterr().err
        assert ("toy DE" in err) == shown, err
        if shown:
            assert f"{TOY.generations}/{TOY.generations}" in err.replace("\r", "\n")
        np.testing.assert_array_equal(res.best_u, ref.best_u)


def test_nan_region_never_becomes_the_elite(toy_batch):
    _, _, res = toy_batch
    # data set 3: the unconstrained optimum u0 = 0.3 lies in the NaN region u0 < 0.6
    best, fit = res.best_u[24:32], res.best_fitness[24:32]
    assert np.all(np.isfinite(fit)) and np.all(best[:, 0] >= 0.6)
    assert np.all(np.isfinite(res.fitness[24:32]) | (res.population[24:32, :, 0] < 0.6))
    assert np.all(np.isfinite(res.history[24:32, -1]))


def test_batched_runs_equal_separate_runs(toy_batch):
    """Each data set alone (its 8 seeds repeated to the same batch size, so the compiled
    program is shared) gives exactly what it got in the batch of 4 data sets x 8 seeds."""
    keys, data, res = toy_batch
    for i in range(4):
        sl = slice(8 * i, 8 * (i + 1))
        alone = run_de(toy_fitness, np.tile(keys[sl], (4, 1)),
                       (np.tile(data[0][sl], (4, 1)), np.tile(data[1][sl], 4)), TOY_DIM, TOY)
        for j in range(4):
            np.testing.assert_array_equal(alone.best_u[8 * j: 8 * (j + 1)], res.best_u[sl])
            np.testing.assert_array_equal(alone.history[8 * j: 8 * (j + 1)], res.history[sl])


def test_a_stop_after_a_chunk_is_a_run_of_that_many_generations(toy_batch):
    """run_de's ``stop``: asked after every chunk but the last with the runs' best points;
    stopping after the first chunk gives exactly the run of that many generations, and a
    stop that never says so gives the full run."""
    from dataclasses import replace

    keys, data, res = toy_batch
    asked = []

    def stop_after_first(best_u):
        asked.append(np.asarray(best_u).shape)
        return True

    stopped = run_de(toy_fitness, keys, data, TOY_DIM, TOY, stop=stop_after_first)
    short = run_de(toy_fitness, keys, data, TOY_DIM, replace(TOY, generations=TOY.chunk_generations))
    assert asked == [(32, TOY_DIM)] and stopped.generations == short.generations == TOY.chunk_generations
    for name in ("best_u", "best_fitness", "history", "population", "fitness"):
        np.testing.assert_array_equal(getattr(stopped, name), getattr(short, name))
    assert stopped.history.shape == (32, TOY.chunk_generations)
    asked.clear()
    never = run_de(toy_fitness, keys, data, TOY_DIM, TOY, stop=lambda u: asked.append(1) or False)
    assert len(asked) == -(-TOY.generations // TOY.chunk_generations) - 1 and never.generations == TOY.generations
    np.testing.assert_array_equal(never.best_u, res.best_u)
    np.testing.assert_array_equal(never.history, res.history)


def test_agreeing_sets_against_a_plain_loop():
    from afrjax.identify.search import agreeing_sets

    rng = np.random.default_rng(3)
    rtol = 1e-9
    for _ in range(400):
        n_data, n_seeds, dim = int(rng.integers(1, 4)), int(rng.integers(1, 5)), 3
        f = 2.0 + rng.choice([0.0, 1e-12, 1e-8, 1e-3], size=(n_data, n_seeds))
        if rng.random() < 0.1:
            f[rng.integers(n_data), rng.integers(n_seeds)] = rng.choice([np.nan, np.inf])
        u = 0.5 + rng.choice([0.0, 1e-7, 1e-3], p=[0.6, 0.3, 0.1], size=(n_data, n_seeds, dim))
        got = agreeing_sets(f, u, rtol)
        assert got.shape == (n_data,)
        for i in range(n_data):
            expect = n_seeds >= 2
            for s in range(n_seeds):
                expect &= bool(np.isfinite(f[i, s])) and f[i, s] - np.nanmin(f[i]) <= rtol * np.nanmin(f[i])
                for t in range(n_seeds):
                    expect &= all(abs(u[i, s, k] - u[i, t, k]) <= math.sqrt(rtol) for k in range(dim))
            assert bool(got[i]) == expect


def toy_residuals_one(u, d):
    """One minimum, at ``d`` (inside the box)."""
    return u - d


def toy_residuals_two(u, d):
    """Two minima of equal depth, u0 = d0 and u0 = 1 - d0 (u1 = d1)."""
    return jnp.stack([4.0 * (u[0] - d[0]) * (u[0] - 1.0 + d[0]), u[1] - d[1]])


def _sum_sq(res):
    return lambda u, d: jnp.sum(res(u, d) ** 2)


_TOY_ONE = Problem(_sum_sq(toy_residuals_one), toy_residuals_one)
_TOY_TWO = Problem(_sum_sq(toy_residuals_two), toy_residuals_two)


def test_the_search_stops_early_where_its_seeds_agree_and_not_where_they_cannot():
    """Early stop: on one minimum every seed polishes to it after the first chunk, and the
    result equals the search of every generation; on two minima of equal fitness the seeds
    polish to both (the same fitness, points apart): every generation runs, as it does with
    fewer than EARLY_STOP_MIN_SEEDS seeds."""
    from afrjax.identify.search import search

    de = DESettings(population_size=16, generations=60, chunk_generations=20, check_generations=20)
    data = np.array([[0.2, 0.6], [0.7, 0.35]])
    kw = dict(dim=2, n_seeds=8, polish_steps=20, n_samples=4.0, offset=1.0)
    key = jax.random.PRNGKey(5)
    on = search(_TOY_ONE, data, key, de=de, **kw)
    off = search(_TOY_ONE, data, key, de=DESettings(**{**de.__dict__, "early_stop_rtol": 0.0}), **kw)
    assert on.timings["de_generations"] == 20 and off.timings["de_generations"] == 60
    assert on.history.shape == (2, 8, 20) and off.history.shape == (2, 8, 60)
    np.testing.assert_allclose(on.best_u(), data, atol=1e-9)
    np.testing.assert_allclose(on.best_u(), off.best_u(), atol=1e-9)
    from afrjax.identify.search import EARLY_STOP_MIN_SEEDS

    few = search(_TOY_ONE, data, key, de=de, **{**kw, "n_seeds": EARLY_STOP_MIN_SEEDS - 1})
    assert few.timings["de_generations"] == 60  # too few seeds to stop on
    two = search(_TOY_TWO, data, key, de=de, **kw)
    two_off = search(_TOY_TWO, data, key, de=DESettings(**{**de.__dict__, "early_stop_rtol": 0.0}), **kw)
    u0 = two.u[..., 0]
    for i, d0 in enumerate(data[:, 0]):  # the premise: both minima among the seeds
        assert np.any(np.abs(u0[i] - d0) < 1e-6) and np.any(np.abs(u0[i] - (1 - d0)) < 1e-6)
    # they do not agree, but every seed stays in its minimum: stalled after the second chunk
    assert two.timings["de_generations"] == 40 and two_off.timings["de_generations"] == 60
    np.testing.assert_allclose(two.fitness.min(axis=1), two_off.fitness.min(axis=1), rtol=1e-12)
    # checks after the first chunk and at multiples of check_generations (20, 40, 80), and
    # staying put must last that long: the check at 80 finds the seeds where they were at 40
    longer = DESettings(**{**de.__dict__, "generations": 100, "check_generations": 40})
    assert search(_TOY_TWO, data, key, de=longer, **kw).timings["de_generations"] == 80


def toy_residuals_many(u, d):
    """A linear least-squares problem of 600 residuals, ``A (u - t) + e``: one minimum."""
    A, t, e = d
    return A @ (u - t) + e


def test_a_float32_search_stops_early_with_its_seeds_agreeing_to_its_rounding():
    """float32 (the Python API's default precision): seeds polished to one optimum differ by
    some ulp of the fitness, far more than the default 1e-9, so the tolerance is floored at
    EARLY_STOP_MIN_ULPS ulp of the dtype (early_stop_tolerance): the search stops after the
    first chunk, and its result is the full search's to float32's rounding. In float64 the
    floor leaves 1e-9 as it is. Reference: numpy's least squares in float64."""
    from afrjax.identify.search import (EARLY_STOP_MIN_ULPS, Problem, agreeing_sets,
                                        early_stop_tolerance, search)

    assert early_stop_tolerance(1e-9, np.float64) == 1e-9
    assert early_stop_tolerance(1e-9, np.float32) == EARLY_STOP_MIN_ULPS * float(np.finfo(np.float32).eps)
    assert early_stop_tolerance(1e-3, np.float32) == 1e-3 and early_stop_tolerance(0.0, np.float32) == 0.0
    rng = np.random.default_rng(12)
    n_data = 2
    A = rng.standard_normal((n_data, 600, 2))
    t = rng.uniform(0.3, 0.7, (n_data, 2))
    e = 0.05 * rng.standard_normal((n_data, 600))
    problem = Problem(_sum_sq(toy_residuals_many), toy_residuals_many)
    de = DESettings(population_size=16, generations=60, chunk_generations=20, check_generations=20)
    kw = dict(dim=2, n_seeds=4, polish_steps=20, n_samples=600.0, offset=0.0, dtype=jnp.float32)
    data = tuple(np.asarray(x, np.float32) for x in (A, t, e))
    key = jax.random.PRNGKey(3)
    on = search(problem, data, key, de=de, **kw)
    off = search(problem, data, key, de=DESettings(**{**de.__dict__, "early_stop_rtol": 0.0}), **kw)
    assert on.timings["de_generations"] == 20 and off.timings["de_generations"] == 60
    # the premise: after the first chunk the polished seeds do not agree to 1e-9
    assert not np.any(agreeing_sets(on.fitness, on.u, 1e-9))
    u_ls = np.stack([t[i] - np.linalg.lstsq(A[i], e[i], rcond=None)[0] for i in range(n_data)])
    for res in (on, off):
        np.testing.assert_allclose(res.best_u(), u_ls, atol=2e-5)
    np.testing.assert_allclose(on.fitness.min(axis=1), off.fitness.min(axis=1), rtol=1e-5)
    # float64: the floor is below 1e-9, the seeds agree to it
    kw64 = {**kw, "dtype": jnp.float64}
    on64 = search(problem, tuple(np.asarray(x) for x in (A, t, e)), key, de=de, **kw64)
    assert on64.timings["de_generations"] == 20 and np.all(agreeing_sets(on64.fitness, on64.u, 1e-9))
    np.testing.assert_allclose(on64.best_u(), u_ls, atol=1e-9)


def test_stalled_sets_against_a_plain_loop():
    from afrjax.identify.search import stalled_sets

    rng = np.random.default_rng(4)
    rtol = 1e-9
    for _ in range(400):
        n_data, n_seeds = int(rng.integers(1, 4)), int(rng.integers(1, 5))
        g = 2.0 + rng.random((n_data, n_seeds))
        f = g * (1 + rng.choice([0.0, 1e-12, -1e-12, 1e-8, -1e-3], size=(n_data, n_seeds)))
        if rng.random() < 0.1:
            (f if rng.random() < 0.5 else g)[rng.integers(n_data), rng.integers(n_seeds)] = rng.choice([np.nan, np.inf])
        got = stalled_sets(f, g, rtol)
        for i in range(n_data):
            expect = all(math.isfinite(f[i, s]) and math.isfinite(g[i, s]) and abs(f[i, s] - g[i, s]) <= rtol * abs(g[i, s])
                         for s in range(n_seeds))
            assert bool(got[i]) == expect


def toy_residuals_rugged(u, d):
    """Many smooth minima (a Rastrigin-like surface around ``d``): the seeds move between
    basins from chunk to chunk, and agree late or never."""
    z = 6.0 * (u - d)
    return jnp.concatenate([z, jnp.sqrt(10.0) * jnp.sin(jnp.pi * z)])


@pytest.mark.parametrize("stall_chunks", [1, 2])
def test_the_early_stop_is_the_first_chunk_whose_polish_agrees_or_repeats_the_one_before(stall_chunks):
    """The rule against a plain loop over chunks: the same search run for 1, 2, ... chunks
    with the stop off (a run of k chunks is the first k chunks of a longer one), its polish
    per seed read off at each check (the first chunk, then every ``check_generations``: each
    chunk, or every second); DE must stop after the first check where every data set's
    seeds agree or all polish to their values of the check ``check_generations`` before,
    with that polish's result."""
    from afrjax.identify.search import agreeing_sets, search, stalled_sets

    chunk, n_chunks = 5, 12
    data = np.array([[0.45, 0.52], [0.6, 0.4], [0.5, 0.5]])
    kw = dict(dim=2, n_seeds=4, polish_steps=20, n_samples=4.0, offset=1.0)
    key = jax.random.PRNGKey(11)
    problem = Problem(_sum_sq(toy_residuals_rugged), toy_residuals_rugged)
    de_on = DESettings(population_size=8, generations=chunk * n_chunks, chunk_generations=chunk,
                       check_generations=stall_chunks * chunk)
    expect, checks = n_chunks * chunk, []
    for k in range(1, n_chunks):
        if k > 1 and k % stall_chunks:
            continue  # not a check
        r = search(problem, data, key, de=DESettings(**{**de_on.__dict__, "generations": k * chunk,
                                                         "early_stop_rtol": 0.0}), **kw)
        done = agreeing_sets(r.fitness, r.u, de_on.early_stop_rtol)
        before = [f for kk, f in checks if kk <= k - stall_chunks]
        if before:
            done |= stalled_sets(r.fitness, before[-1], de_on.early_stop_rtol)
        checks.append((k, r.fitness))
        if done.all():
            expect, want = k * chunk, r
            break
    # the premise: seeds that still move between basins after the second chunk, and settle
    assert 2 * chunk < expect < n_chunks * chunk
    on = search(problem, data, key, de=de_on, **kw)
    assert on.timings["de_generations"] == expect
    np.testing.assert_allclose(on.fitness, want.fitness, rtol=1e-12)
    np.testing.assert_allclose(on.u, want.u, atol=1e-12)


def test_identify_with_the_defaults_stops_early_with_the_result_of_every_generation(paper_cfg):
    """The default scenario at two operating points: the early stop ends DE before
    ``identify.generations`` and the parameters equal those of every generation
    (``identify.early_stop_rtol=0``) to 1e-8."""
    for point in ([], ["engine.speed_rpm=4000", "engine.ivo_base_deg=190", "seed=3"]):
        runs = {}
        for name, rtol in (("on", []), ("off", ["identify.early_stop_rtol=0"])):
            cfg = load_config(["identify.progress=false", *point, *rtol])
            runs[name] = identify(simulate_log(cfg), cfg)
        assert runs["on"].timings["de_generations"] < paper_cfg.identify.generations
        assert runs["off"].timings["de_generations"] == paper_cfg.identify.generations
        for name in ("c", "K"):
            np.testing.assert_allclose(getattr(runs["on"], name), getattr(runs["off"], name), atol=1e-8)


def test_two_device_sharding_equals_one_device(toy_batch):
    assert len(jax.devices()) == 2
    keys, data, res = toy_batch
    one = run_de(toy_fitness, keys, data, TOY_DIM, TOY, mesh=batch_mesh(jax.devices()[:1]))
    np.testing.assert_array_equal(one.best_u, res.best_u)
    np.testing.assert_array_equal(one.best_fitness, res.best_fitness)


def test_shard_batch_places_leaves_on_devices_and_leaves_host_leaves_to_a_one_device_call():
    from afrjax.identify.sharding import shard_batch

    x, y = np.arange(8.0).reshape(4, 2), np.arange(4)
    two = batch_mesh()
    assert two.devices.size == 2
    px, py = shard_batch((x, y), two)  # two devices: every leaf split over them
    for p, ref in ((px, x), (py, y)):
        assert len(p.sharding.device_set) == 2
        np.testing.assert_array_equal(np.asarray(p), ref)
    again = shard_batch((px, py), two)
    assert again[0] is px and again[1] is py  # already placed: passed through
    one = batch_mesh(jax.devices()[:1])
    hx, hy = shard_batch((x, y), one)  # the default device alone: host leaves stay host
    assert hx is x and hy is y
    other = batch_mesh(jax.devices()[1:])  # another device alone: placed there
    ox = shard_batch(x, other)
    assert ox.sharding.device_set == {jax.devices()[1]}
    moved = shard_batch(px, one)  # a jax array placed elsewhere is moved
    assert moved.sharding.device_set == {jax.devices()[0]}
    np.testing.assert_array_equal(np.asarray(moved), x)


def test_host_arrays_reads_every_leaf_as_numpy_as_device_get_does():
    """``host_arrays``: the same values and dtypes as ``jax.device_get``, as numpy arrays,
    for leaves split over two devices, on one device, and already on the host."""
    from afrjax._jax import host_arrays
    from afrjax.identify.sharding import shard_batch

    x = np.arange(8.0).reshape(4, 2)
    tree = {"split": shard_batch(x, batch_mesh()), "one": jax.numpy.arange(3, dtype=jax.numpy.int32),
            "host": np.ones(2, np.float32), "scalar": jax.numpy.float64(2.5)}
    got, ref = host_arrays(tree), jax.device_get(tree)
    assert jax.tree.structure(got) == jax.tree.structure(ref)
    for g, r in zip(jax.tree.leaves(got), jax.tree.leaves(ref)):
        assert isinstance(g, np.ndarray) and g.dtype == r.dtype
        np.testing.assert_array_equal(g, r)


def test_distinct_indices_are_distinct_and_uniform():
    P, n = 6, 60000
    members = jnp.asarray(np.tile(np.arange(P), n // P))
    keys = jax.random.split(jax.random.PRNGKey(0), n)
    free = jax.jit(jax.vmap(lambda k, m: jnp.stack(distinct_indices(k, P, m))))
    based = jax.jit(jax.vmap(lambda k, m: jnp.stack(distinct_indices(k, P, m, base=jnp.int32(2)))))
    for draw in (free, based):
        r = np.asarray(draw(keys, members))
        full = np.column_stack([np.asarray(members), r])
        distinct = np.array([len(set(row)) for row in full])
        assert np.all(distinct == np.where(full[:, 1] == full[:, 0], 3, 4))
        for col in (1, 2):  # r2, r3: uniform over the allowed indices
            counts = np.array([np.mean(r[np.asarray(members) == 0, col] == j) for j in range(P)])
            allowed = counts > 0
            q = 1 / allowed.sum()
            np.testing.assert_allclose(counts[allowed], q, atol=5 * np.sqrt(q * (1 - q) / (n / P)))


# --- identification on event-model data ---------------------------------------------

@pytest.fixture(scope="module")
def steady_results(logs):
    cfg = cfg_of()
    return identify_many([logs["zoh"], logs["zoh_noise"], logs["small_zoh"]], cfg)


def _truth(cfg=None):
    return true_params(cfg or cfg_of())


def test_identify_noise_free_recovers_k_and_c(steady_results):
    p = _truth()
    for res in (steady_results[0], steady_results[2]):  # 40 sets; 12 sets (padded batch)
        assert np.max(np.abs(res.c - np.asarray(p.c))) < 1e-4
        assert np.max(np.abs(res.K - np.asarray(p.K))) < 1e-4
        assert res.fitness < res.fitness_de
        assert res.identifiability.rank == res.identifiability.n_free == 7
        assert not [w for w in res.warnings if "identifiable" in w or "conditioned" in w]
        assert abs(np.sum(res.c) - 1) < 1e-12


def test_identify_without_the_analysis_is_the_same_fit(logs):
    """``analysis=False`` (the losing side of ``mixing.deviation=auto`` needs only its fit):
    the same search to the bit, no Fisher analysis, no warning that is not also the full one's."""
    from afrjax.identify.pipeline import identify_many as identify_prepared
    from afrjax.workflows.identify import settings_from_config, space_from_config

    cfg, log = cfg_of(), logs["small_zoh"]
    st = settings_from_config(cfg, log)
    sp = space_from_config(cfg, st.layout, log)
    full, = identify_prepared([log], st, sp, jax.random.PRNGKey(3), speed_rpm=1600.0)
    bare, = identify_prepared([log], st, sp, jax.random.PRNGKey(3), speed_rpm=1600.0, analysis=False)
    assert bare.identifiability is None and full.identifiability.rank == 7
    assert bare.fitness == full.fitness and bare.seed_fitness == full.seed_fitness
    np.testing.assert_array_equal(bare.K, full.K)
    np.testing.assert_array_equal(bare.c, full.c)
    assert set(bare.warnings) <= set(full.warnings)


def test_identify_with_sensor_noise_within_tolerance(steady_results):
    p = _truth()
    res = steady_results[1]
    dc = np.abs(res.c - np.asarray(p.c))
    dK = np.abs(res.K - np.asarray(p.K))
    assert dc.max() <= 0.005 and dK.max() <= 0.003
    se = res.identifiability.std_errors
    se_c = np.array([se[f"c_{j + 1}"] for j in range(4)])
    se_K = np.array([se[f"K_{j + 1}"] for j in range(4)])
    assert np.all(dc <= 5 * se_c) and np.all(dK <= 5 * se_K)
    assert res.identifiability.sigma == pytest.approx(0.01, rel=0.1)
    assert set(res.seed_spread) == set(res.names)


def _jacobian_analysis(log, layout, spec, params):
    data = steady_data(log)[0] if spec.kind == "steady" else transient_data(log)[0]
    batched = lambda t: jax.tree.map(lambda x: jnp.asarray(x)[None], t)
    r, J = jacobian_batch(batched(params), batched(data), layout=layout, spec=spec)
    return analyse(r[0], J[0], data, layout=layout, spec=spec,
                   delay_events=float(params.delay_events))


def test_group_dispersion_measures_how_much_correlated_group_means_scatter():
    """Standard errors from group means whose samples are correlated within each group (AR(1),
    as the sensor's lag makes of the charge scatter) against the Monte Carlo scatter of the
    estimates (plain numpy least squares): the errors are too small by about
    sqrt((1 + rho) / (1 - rho)), and sqrt(dispersion) is that factor. Independent samples keep
    the dispersion near 1."""
    from afrjax.identify.identifiability import fisher_analysis, group_dispersion

    rng = np.random.default_rng(3)
    n_groups, n_per, rho, sd = 48, 40, 0.7, 0.05
    X = np.c_[np.ones(n_groups), rng.uniform(-1, 1, n_groups)]  # a level and a slope per group
    beta = np.array([14.7, 0.3])
    w = np.sqrt(n_per)

    def one(rho):
        e = np.empty((n_groups, n_per))
        e[:, 0] = rng.standard_normal(n_groups)
        for t in range(1, n_per):  # stationary AR(1), unit variance
            e[:, t] = rho * e[:, t - 1] + np.sqrt(1 - rho ** 2) * rng.standard_normal(n_groups)
        y = (X @ beta)[:, None] + sd * e
        mean = y.mean(axis=1)
        b = np.linalg.lstsq(X, mean, rcond=None)[0]
        r = w * (mean - X @ b)
        sse = float(np.sum(r * r) + np.sum((y - mean[:, None]) ** 2))
        names = ("level", "slope")
        plain = fisher_analysis(r, w * X, names, np.eye(2), sse, n_groups * n_per)
        grouped = fisher_analysis(r, w * X, names, np.eye(2), sse, n_groups * n_per, n_groups=n_groups)
        assert grouped.std_errors == plain.std_errors  # reported as counted, not scaled
        scaled = grouped.std_errors["slope"] * np.sqrt(max(grouped.dispersion, 1.0))
        return b[1], plain.std_errors["slope"], scaled, grouped.dispersion

    for rho_, expect_low in ((rho, True), (0.0, False)):
        runs = np.array([one(rho_) for _ in range(400)])
        scatter = np.std(runs[:, 0])
        plain_se, grouped_se, disp = np.median(runs[:, 1]), np.median(runs[:, 2]), np.median(runs[:, 3])
        assert grouped_se == pytest.approx(scatter, rel=0.15)
        if expect_low:
            assert plain_se < 0.6 * scatter and disp > 3.0
        else:
            assert plain_se == pytest.approx(scatter, rel=0.15) and disp == pytest.approx(1.0, abs=0.1)
    # the rule itself: sum r^2 / ((groups - rank) sigma^2), 1 where it cannot be formed
    r = np.array([0.3, -0.1, 0.2, 0.0])
    assert group_dispersion(r, 0.1, 1, 4) == pytest.approx(np.sum(r ** 2) / (3 * 0.01))
    assert group_dispersion(r, 0.1, 4, 4) == 1.0 and group_dispersion(r, 0.0, 1, 4) == 1.0
    assert group_dispersion(r, 0.1, 1, None) == 1.0


def test_tustin_warning_names_the_alternating_pattern(logs):
    p = _truth()
    out = _jacobian_analysis(logs["tustin"], SpaceLayout(), ObjectiveSpec("steady", "tustin"), p)
    assert out.rank == 6 and out.undetermined == ["c_1 - c_2 + c_3 - c_4"]
    (warn,) = [w for w in out.warnings if "not identifiable" in w]
    assert "c_1 - c_2 + c_3 - c_4" in warn and "arbitrary" in warn and "S(-1) = 0" in warn
    assert all(out.std_errors[f"c_{j}"] is None for j in range(1, 5))
    assert all(out.std_errors[f"K_{j}"] is not None for j in range(1, 5))
    zoh = _jacobian_analysis(logs["zoh"], SpaceLayout(), ObjectiveSpec("steady", "zoh"), p)
    assert zoh.rank == 7 and not zoh.warnings


def test_sensor_needs_transients_steady_sets_are_rank_deficient(logs):
    p = _truth()
    lay = SpaceLayout(fit_sensor=True)
    steady = _jacobian_analysis(logs["small_zoh"], lay, ObjectiveSpec("steady", "zoh"), p)
    assert steady.rank == steady.n_free - 2 == 7  # H at z = i, -1: 3 numbers for c, T, d
    assert "H(z) = M(z) D(z) S(z)" in steady.warnings[0] and "simulate" in steady.warnings[0]
    assert len(steady.undetermined) == 2
    assert steady.std_errors["time_constant_s"] is None and steady.std_errors["K_1"] is not None
    trans = _jacobian_analysis(logs["small_zoh"], lay, ObjectiveSpec("simulate", "zoh"), p)
    assert trans.rank == 9 and not trans.warnings


ALL_TEN = ["identify.fit_sensor=true", "identify.population_size=32", "identify.generations=60",
           "identify.n_seeds=4", "identify.strategy=best1", "identify.chunk_generations=30",
           "identify.delay_bounds_events=[0,6]"]


def test_all_ten_jointly_from_the_transitions(logs):
    """All ten from transients: K and T exactly; c and the delay up to the exact
    alternative that moves a root of M(z) D(z) between them, which the result names."""
    from afrjax.identify.identifiability import equivalent_taps_and_delay

    res = identify(logs["small"], cfg_of(*ALL_TEN))
    assert res.objective == "simulate"
    truth = _truth()
    np.testing.assert_allclose(res.K, truth.K, atol=1e-4)
    assert float(res.params.time_constant_s) == pytest.approx(0.05, abs=1e-4)
    found = (np.asarray(res.c), float(res.params.delay_events))
    candidates = [(np.asarray(truth.c), 2.3)] + equivalent_taps_and_delay(truth.c, 2.3)
    assert len(candidates) == 2  # the truth and one exact alternative
    assert any(np.max(np.abs(found[0] - cc)) < 1e-4 and abs(found[1] - dd) < 1e-4 for cc, dd in candidates)
    (warn,) = [w for w in res.warnings if "not unique" in w]
    other = [cc for cc, dd in candidates if abs(found[1] - dd) > 1e-3][0]
    assert f"{other[0]:.4f}" in warn
    assert res.identifiability.rank == 9
    # reported for every parameter: the standard deviation over the seeds' parameters
    assert list(res.seed_spread) == list(res.names)
    np.testing.assert_allclose([res.seed_spread[n] for n in res.names], np.std(res.seed_params, axis=0),
                               rtol=1e-12)
    assert len(res.seed_fitness) == 4


def test_sensor_step_recovers_lag_and_delay_and_reports_the_tradeoff():
    cfg = cfg_of("scenario=sensor-step", "sensor.noise_std=0", "identify.generations=30")
    log = simulate_log(cfg)
    res = identify_sensor_step(log, cfg)
    assert res.time_constant_s == pytest.approx(0.05, abs=1e-4)
    assert res.delay_events == pytest.approx(2.0, abs=1e-4)
    np.testing.assert_allclose(res.K, _truth().K, atol=1e-4)
    # assuming no mixing moves the delay and the lag (the trade-off), and the warning says by how much
    alt = res.no_mixing
    assert abs(alt["delay_events"] - 2.0) > 0.2 and alt["fitness"] > 100 * res.fitness
    warn = res.warnings[0]
    assert "assumed c" in warn and f"{alt['delay_events']:.4g}" in warn
    assert res.identifiability.rank == 2


def test_sensor_steps_take_each_logs_own_taps():
    """Two step logs of plants with different taps, in one call with one row of assumed taps
    per log: each, given its own plant's taps, recovers the true lag and delay; given the
    other's, its delay moves (the trade-off the single-row call cannot avoid)."""
    from afrjax.identify.pipeline import IdentifySettings
    from afrjax.identify.objective import ObjectiveSpec
    from afrjax.identify.sensor_step import identify_sensor_steps
    from afrjax.workflows.identify import de_settings_from_config

    taps = ([0.516, 0.278, 0.132, 0.074], [0.35, 0.3, 0.2, 0.15])
    cfgs = [cfg_of("scenario=sensor-step", "sensor.noise_std=0", "identify.generations=30", f"mixing.c={list(c)}")
            for c in taps]
    steps = [simulate_log(c) for c in cfgs]
    cfg = cfgs[0]
    settings = IdentifySettings(spec=ObjectiveSpec("sensor-step", "zoh", int(cfg.sensor.max_delay_events),
                                                   str(cfg.mixing.by)),
                                de=de_settings_from_config(cfg.identify), n_seeds=2, polish=True, polish_steps=20)
    own = identify_sensor_steps(steps, np.asarray(taps), settings, jax.random.PRNGKey(0), no_mixing=False)
    swapped = identify_sensor_steps(steps, np.asarray(taps[::-1]), settings, jax.random.PRNGKey(0), no_mixing=False)
    for r, c in zip(own, taps):
        np.testing.assert_allclose(r.c_assumed, c)
        assert r.time_constant_s == pytest.approx(0.05, abs=1e-3) and r.delay_events == pytest.approx(2.0, abs=1e-3)
    assert all(abs(r.delay_events - 2.0) > 0.1 for r in swapped)


# --- RLS -------------------------------------------------------------------------

def np_rls_regressors(log, T, d, disc):
    """Per-phase regressors through the sensor, built with the numpy event-model loop."""
    L = np.asarray(log.afr_cylinder)
    n, n_cyl = len(L), 4
    X = np.zeros((n, 16))
    for p in range(n_cyl):
        for j in range(4):
            # the junction signal 1{k mod 4 = p} L_ev(k - j), periodic before event 0
            k = np.arange(n)
            idx = np.where(k - j >= 0, k - j, (k - j) % n_cyl)
            z = np.where(k % n_cyl == p, L[idx], 0.0)
            X[:, 4 * p + j] = np_filter(z, T, d, disc, 120.0 / (log.speed_rpm[0] * n_cyl))
    return X


def np_filter(z, T, d, disc, ts, n_pre_cycles=100):
    zx = np.concatenate([np.tile(z[:4], n_pre_cycles), z])
    return np_delayed_lag(zx, T, d, disc, ts, 0.0)[4 * n_pre_cycles:]


@pytest.mark.parametrize("disc, d", [("zoh", 2.0), ("tustin", 1.6)])
def test_rls_matches_numpy_least_squares(disc, d):
    cfg = cfg_of("sensor.noise_std=0.01", f"sensor.discretisation={disc}", f"sensor.delay_events={d}",
                 "scenarios.identification.n_sets=8", "scenarios.identification.set_cycles=8")
    log = simulate_log(cfg)
    X = np_rls_regressors(log, 0.05, d, disc)
    y = log.afr_sensor
    theta, *_ = np.linalg.lstsq(X, y, rcond=None)
    ridge = np.linalg.solve(X.T @ X + np.eye(16) / 1e6, X.T @ y)  # RLS from P0 = 1e6 I
    res = identify_c_phase(log, 0.05, d, discretisation=disc)
    np.testing.assert_allclose(res.c_by_phase.ravel(), ridge, atol=1e-9)
    np.testing.assert_allclose(res.c_by_phase.ravel(), theta, atol=1e-5)  # ridge bias 1/P0
    # rows in cylinder order: row of cylinder log.cylinder[p] is phase p
    for p in range(4):
        np.testing.assert_array_equal(res.c_phase[log.cylinder[p] - 1], res.c_by_phase[p])
    assert res.rmse_afr == pytest.approx(0.01, rel=0.15)


def test_rls_condition_number_matches_the_singular_values_of_the_scaled_regression(logs):
    from afrjax.identify.rls import rls_regression, scaled_condition_number

    def by_svd(X):
        s = np.linalg.svd(X / np.linalg.norm(X, axis=0), compute_uv=False)
        return s[0] / s[-1]

    rng = np.random.default_rng(5)
    X, _, w = rls_regression(logs["small_zoh"], 0.05, 2.0)
    X = np.asarray(X)[np.asarray(w) > 0]
    base = rng.normal(size=(500, 6)) * [1.0, 1e3, 1e-2, 1.0, 5.0, 1.0]  # scaling is divided out
    cases = [X, base]
    for eps in (1e-3, 1e-5):  # nearly collinear columns: condition ~1e3, ~1e5
        near = base.copy()
        near[:, 5] = near[:, 0] + eps * rng.normal(size=500)
        cases.append(near)
    for A in cases:
        assert scaled_condition_number(A) == pytest.approx(by_svd(A), rel=1e-4)
    assert by_svd(cases[-1]) > 1e4
    singular = base.copy()
    singular[:, 5] = 2 * singular[:, 0]
    assert scaled_condition_number(singular) > 1e6  # singular: inf, or above any threshold
    # a log whose cylinders all run at one A/F: the phases' regressors are collinear -> warning
    flat = logs["small_zoh"]
    from dataclasses import replace
    res = identify_c_phase(replace(flat, afr_cylinder=np.full(flat.n_events, 14.6)), 0.05, 2.0)
    assert res.condition_number > 1e6 and any("badly conditioned" in m for m in res.warnings)


def test_rls_noise_free_recovers_taps_per_phase(logs):
    res = identify_c_phase(logs["small_zoh"], 0.05, 2.0)
    np.testing.assert_allclose(res.c_phase, np.tile(_truth().c, (4, 1)), atol=1e-6)
    np.testing.assert_allclose(res.sums, 1.0, atol=1e-6)


def test_sensor_filter_equals_the_event_model(logs):
    log = logs["small"]
    p = make_params(_truth().K, [1.0, 0.0, 0.0, 0.0], 0.05, 2.3)
    y_sim = simulate(p, log.inputs()).afr_sensor
    L = np.asarray(simulate(p, log.inputs()).afr_cylinder)
    y = sensor_filter(L[:, None], 120.0 / (log.speed_rpm * 4), 0.05, 2.3)[:, 0]
    np.testing.assert_allclose(y, y_sim, rtol=1e-12)
    Z = np.asarray(phase_regressors(jnp.asarray(L), 4, 4))
    np.testing.assert_allclose(Z.reshape(-1, 4, 4).sum(axis=1)[:, 0], L)


def test_rls_equals_batch_least_squares_on_random_data():
    rng = np.random.default_rng(3)
    X = rng.normal(size=(300, 5))
    y = X @ rng.normal(size=5) + 0.1 * rng.normal(size=300)
    w = np.ones(300)
    w[[3, 50]] = 0.0
    theta = rls(jnp.asarray(X), jnp.asarray(y), jnp.asarray(w)).theta
    ref, *_ = np.linalg.lstsq(X[w > 0], y[w > 0], rcond=None)
    np.testing.assert_allclose(theta, ref, atol=1e-6)


def test_rls_final_state_in_closed_form_equals_the_recursion():
    """identify_c_phase takes the closed form; it must be the recursion's end state (theta and
    P), on random data and on the real per-phase regression of a log (16 taps, 4800 samples)."""
    rng = np.random.default_rng(4)
    X = rng.normal(size=(400, 6)) * [1.0, 3.0, 10.0, 0.5, 2.0, 1.0]
    y = X @ rng.normal(size=6) + 0.1 * rng.normal(size=400)
    w = (rng.uniform(size=400) > 0.1).astype(float)
    for delta in (1e6, 10.0):
        rec = rls(jnp.asarray(X), jnp.asarray(y), jnp.asarray(w), delta=delta)
        closed = rls_final_state(X, y, w, delta=delta)
        np.testing.assert_allclose(closed.theta, rec.theta, rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(closed.P, rec.P, rtol=1e-7, atol=1e-12)
    cfg = cfg_of()
    log = simulate_log(cfg)
    Xr, yr, wr = rls_regression(log, 0.05, 2.0)
    rec = rls(Xr, yr, wr).theta
    np.testing.assert_allclose(rls_final_state(Xr, yr, wr).theta, rec, rtol=1e-8, atol=1e-10)


# --- words, errors, CLI ------------------------------------------------------------

def test_seed_disagreement_warns_only_for_equally_good_distinct_optima():
    from afrjax.identify import seed_disagreement

    names = ("c_1", "delay_events")
    se = {"c_1": 0.002, "delay_events": 0.004}
    n, sigma = 4800, 0.0204
    f_best = 100 * sigma * np.sqrt((n - 2) / n)
    same_fit = [f_best, f_best * (1 + 1e-5), f_best * 1.5]
    w = seed_disagreement(names, same_fit, [[0.516, 2.0], [0.79, 2.35], [0.3, 1.0]], se, sigma, n, 2)
    assert w.startswith("2 of 3 seeds") and "c_1 0.516 .. 0.79" in w and "delay_events 2 .. 2.35" in w
    assert seed_disagreement(names, same_fit, [[0.516, 2.0], [0.5161, 2.001], [0.3, 1.0]], se, sigma, n, 2) is None
    assert seed_disagreement(names, [f_best, 2 * f_best], [[0.516, 2.0], [0.79, 2.35]], se, sigma, n, 2) is None


def test_describe_combination():
    names = ["K_1", "c_1", "c_2", "c_3", "c_4"]
    assert describe_combination(names, [0, -0.5, 0.5, -0.5, 0.5]) == "c_1 - c_2 + c_3 - c_4"
    assert describe_combination(names, [0.001, 1.0, -0.25, 0, 0]) == "c_1 - 0.25 c_2"


def _one_line_error(fn, match):
    with pytest.raises(AfrjaxError, match=match) as exc:
        fn()
    assert "\n" not in str(exc.value)


def test_bad_inputs_give_one_line_errors(logs):
    log = logs["small"]
    no_sets = simulate_log(cfg_of("scenario=ivct-steps", "sensor.noise_std=0"))
    _one_line_error(lambda: identify(no_sets, cfg_of("identify.objective=steady")), "no steady sets")
    _one_line_error(lambda: identify(log.slice(0, 4), cfg_of()), "too few events")
    _one_line_error(lambda: steady_data(log, settle_fraction=0.999), "no steady sets with a settled cycle")
    _one_line_error(lambda: cfg_of("identify.K_bounds=[0.2,-0.2]"), "identify.K_bounds")
    _one_line_error(lambda: cfg_of("identify.time_constant_bounds_s=[0.3,0.01]"), "time_constant_bounds_s")
    _one_line_error(lambda: make_space(SpaceLayout(), K_bounds=(0.1, -0.1)), "K_bounds")
    _one_line_error(lambda: cfg_of("identify.population_size=3"), "population_size")
    _one_line_error(lambda: DESettings(population_size=3).check(), "population_size.*at least 4")
    _one_line_error(lambda: cfg_of("identify.strategy=best2"), "identify.strategy")
    _one_line_error(lambda: cfg_of("identify.objective=observer"), "identify.objective must be one of")
    _one_line_error(lambda: identify_sensor_step(log.slice(0, 8), cfg_of()), "too few events")


def test_cli_identify_writes_params_and_refuses_to_overwrite(logs, tmp_path, capsys):
    """``afrjax identify LOG --out P.json k=v``: all ten parameters from a transient log
    (the settings of test_all_ten_jointly, so the compiled code is shared), RLS c_phase."""
    from afrjax.cli import main
    from afrjax.data.eventlog import write_event_log
    from afrjax.identify.identifiability import equivalent_taps_and_delay
    from afrjax.paramsfile import read_params

    path = tmp_path / "log.csv"
    write_event_log(logs["small"], path)
    out = tmp_path / "params.json"
    args = ["identify", str(path), "--out", str(out), *FAST, *ALL_TEN]
    assert main(args) == 0
    printed = capsys.readouterr().out
    obj = json.loads(out.read_text())
    for key in ("c", "K", "time_constant_s", "delay_events", "discretisation", "fitness",
                "std_errors", "warnings", "seed_spread", "c_phase", "identified"):
        assert key in obj
    assert "timings" not in obj and "timings:" in printed  # printed, not written
    assert isinstance(obj["warnings"], list) and len(obj["identified"]) == 10
    # the truth or its one exact alternative (as test_all_ten_jointly_from_the_transitions):
    # which of the two a short search lands on moves with the rounding
    candidates = [(np.asarray(_truth().c), 2.3)] + equivalent_taps_and_delay(_truth().c, 2.3)
    c_true, delay = min(candidates, key=lambda cd: abs(obj["delay_events"] - cd[1]))
    assert obj["delay_events"] == pytest.approx(delay, abs=1e-4)
    assert obj["delay_s"] == pytest.approx(delay * 120 / (1600 * 4), rel=1e-4)  # physical, version 2
    assert obj["format_version"] == 2 and obj["operating_point"]["speed_rpm"] == [1600.0, 1600.0]
    assert obj["time_constant_s"] == pytest.approx(0.05, abs=1e-5)
    assert len(obj["std_errors"]["c"]) == 4 and obj["std_errors"]["delay_events"] is not None
    assert len(obj["seed_spread"]["K"]) == 4 and "fitness" in printed
    # RLS's taps of each phase, with the identified sensor: those of the same alternative
    np.testing.assert_allclose(obj["c_phase"], np.tile(c_true, (4, 1)), atol=1e-4)
    read_params(out, n_cyl=4)
    before = out.read_text()
    assert main(args) == 2  # exists: refused before any work
    assert main([*args, "--force"]) == 0  # the same log and seed: a byte-identical file
    assert out.read_text() == before
    assert "exists" in capsys.readouterr().err and out.read_text() == before


def test_cli_sensor_step_then_model_with_that_sensor(logs, tmp_path, capsys):
    """A sensor-step log gives SENSOR.json; ``--sensor SENSOR.json`` then fixes the sensor
    of the model identification (settings shared with the tests above: no new compile)."""
    from afrjax.cli import main
    from afrjax.data.eventlog import write_event_log

    step_log = simulate_log(cfg_of("scenario=sensor-step", "sensor.noise_std=0", "identify.generations=30"))
    step_csv, sensor_json = tmp_path / "step.csv", tmp_path / "sensor.json"
    write_event_log(step_log, step_csv)
    assert main(["identify", str(step_csv), "--out", str(sensor_json), *FAST, "identify.generations=30"]) == 0
    sensor = json.loads(sensor_json.read_text())
    assert sensor["variant"] == "sensor-step"
    assert sensor["identified"] == ["time_constant_s", "delay_events"]
    assert sensor["delay_events"] == pytest.approx(2.0, abs=1e-4)
    assert any("assumed c" in w for w in sensor["warnings"])
    log_csv, out = tmp_path / "sets.csv", tmp_path / "params.json"
    write_event_log(logs["zoh"], log_csv)
    assert main(["identify", str(log_csv), "--out", str(out), "--sensor", str(sensor_json),
                 *FAST, "identify.n_seeds=6"]) == 0
    obj = json.loads(out.read_text())
    assert obj["sensor_source"] == str(sensor_json)
    assert obj["time_constant_s"] == sensor["time_constant_s"]
    assert obj["delay_events"] == sensor["delay_events"]
    np.testing.assert_allclose(obj["c"], _truth().c, atol=1e-4)
    assert obj["std_errors"]["time_constant_s"] is None  # not fitted here
    capsys.readouterr()


def test_settle_warning_when_sets_are_too_short(logs):
    from afrjax.identify.pipeline import settle_warning

    _, info = steady_data(logs["small"])  # sets of 40 events, the first 20 skipped; noise-free
    assert "identify.settle_fraction" in settle_warning(info, 0.05, 2.0, 4, 1600.0, 4)
    _, info = steady_data(logs["zoh"])  # sets of 120 events, 60 skipped
    assert settle_warning(info, 0.05, 2.0, 4, 1600.0, 4) is None


def test_settle_bias_bounds_the_settling_offset_of_a_numpy_sensor_loop():
    """settle_bias_afr against a plain numpy loop of the zoh sensor behind taps and an
    integer delay: a step of 0.8 A/F into a set, the mean offset of the settled part from
    the new level lies between the bound and the bound times rho^n_taps (the taps spread the
    step over n_taps events, the bound takes it whole at once)."""
    from afrjax.identify.pipeline import settle_bias_afr

    c = np.array([0.5, 0.3, 0.15, 0.05])
    for T, ts, d, skip, n in ((0.05, 0.01875, 2, 20, 20), (0.058, 0.0075, 6, 60, 60), (0.3, 0.01875, 3, 30, 90)):
        rho = np.exp(-ts / T)
        u_cyl = np.r_[np.zeros(50), np.full(skip + n + 10, 0.8)]  # the step at event 50
        mix = np.convolve(u_cyl, c)[:len(u_cyl)]
        y = np.zeros(len(u_cyl))
        for k in range(1, len(u_cyl)):
            y[k] = rho * y[k - 1] + (1 - rho) * (mix[k - d - 1] if k - d - 1 >= 0 else 0.0)
        offset = abs(np.mean(y[50 + skip: 50 + skip + n]) - 0.8)
        bound = float(settle_bias_afr(0.8, skip, n, T, d, len(c), ts))
        assert bound * rho ** len(c) <= offset <= bound


def test_settle_warning_weighs_the_transient_against_the_noise():
    """The old criterion (settled to 1e-4 of the step) warned at 4000 rpm on the default sets,
    where the transient is 2 % of the noise and a longer skip only costs samples; a sensor 5x
    slower on the same sets leaves an offset several times the noise and is warned about."""
    from afrjax.identify.datasets import DataInfo
    from afrjax.identify.pipeline import settle_bias_afr, settle_warning

    n_sets, skip, n = 16, 60, 60
    info = DataInfo("steady", n_sets * 120, n_sets * n, n_sets, tuple(range(n_sets)), (skip,) * n_sets, 120,
                    [], (n,) * n_sets, (0.5,) * n_sets, 0.02)
    assert settle_warning(info, 0.058, 6.5, 4, 4000.0, 4) is None
    w = settle_warning(info, 0.3, 6.5, 4, 4000.0, 4)
    bias = float(settle_bias_afr(0.5, skip, n, 0.3, 6.5, 4, 0.0075))
    assert bias > 0.2 * 0.02 / np.sqrt(n / 4)
    assert "identify.settle_fraction" in w and f"{bias:.2g} A/F" in w


def test_cli_tustin_log_warns_and_marks_c_arbitrary(logs, tmp_path, capsys):
    """End to end: Tustin data -> the warning (printed and in PARAMS.json) names
    c_1 - c_2 + c_3 - c_4, c has no standard errors, K is still recovered."""
    from afrjax.cli import main
    from afrjax.data.eventlog import write_event_log

    path, out = tmp_path / "tustin.csv", tmp_path / "params.json"
    write_event_log(logs["tustin"], path)
    assert main(["identify", str(path), "--out", str(out), *FAST, "sensor.discretisation=tustin"]) == 0
    err = capsys.readouterr().err
    obj = json.loads(out.read_text())
    (warn,) = [w for w in obj["warnings"] if "not identifiable" in w]
    assert "c_1 - c_2 + c_3 - c_4" in warn and "arbitrary" in warn and "tustin" in warn
    assert "afrjax: warning: not identifiable" in err
    assert obj["std_errors"]["c"] == [None] * 4 and None not in obj["std_errors"]["K"]
    assert obj["identifiability"]["undetermined"] == ["c_1 - c_2 + c_3 - c_4"]
    np.testing.assert_allclose(obj["K"], _truth().K, atol=1e-6)
    np.testing.assert_allclose(sum(obj["c"]), 1.0, atol=1e-12)


def test_levenberg_marquardt_stops_at_the_least_squares_solution():
    """A residual bilinear in u (so LM iterates), with its exact zero inside the cube, and a
    noisy linear one against numpy's lstsq: the stopping rule ends well before the maximum,
    the cost never rises and stays constant after the stop."""
    from afrjax.identify import levenberg_marquardt, polish_batch

    rng = np.random.default_rng(5)
    A = rng.normal(size=(30, 3))
    u_true = np.array([0.3, 0.6, 0.45])
    b = A @ u_true + 0.01 * rng.normal(size=30)
    lin = lambda u, d: d[0] @ u - d[1]
    res = jax.jit(lambda u0: levenberg_marquardt(lin, u0, (A, b), steps=40))(jnp.full(3, 0.5))
    np.testing.assert_allclose(res.u, np.linalg.lstsq(A, b, rcond=None)[0], atol=1e-10)
    assert 1 <= int(res.n_steps) < 40
    assert np.all(np.diff(np.asarray(res.cost)) <= 0)
    assert np.all(np.asarray(res.cost)[int(res.n_steps):] == res.cost[-1])
    bilinear = lambda u, d: jnp.concatenate([u[:2] * u[2] - d, u[2:] - 0.5])  # zero at (2 d, 0.5)
    target = jnp.asarray([[0.2, 0.3], [0.1, 0.4]])
    u0 = jnp.asarray([[0.9, 0.9, 0.9], [0.1, 0.1, 0.1]])
    out = polish_batch(bilinear, u0, target, steps=50)
    np.testing.assert_allclose(out.u[:, :2], 2 * np.asarray(target), atol=1e-10)
    assert np.all(np.asarray(out.n_steps) < 50)


def test_de_results_do_not_depend_on_the_chunk_size(toy_batch):
    """The chunks are only for the progress bar: the random words of a generation come
    from its own key, so any chunking gives the same runs."""
    keys, data, res = toy_batch
    for chunk in (1, 7):
        other = run_de(toy_fitness, keys, data, TOY_DIM, TOY.__class__(**{**TOY.__dict__, "chunk_generations": chunk}))
        np.testing.assert_array_equal(other.best_u, res.best_u)
        np.testing.assert_array_equal(other.history, res.history)


@pytest.mark.parametrize("strategy", ["rand1", "best1"])
def test_fast_ask_searches_as_well_as_evosax_ask(strategy):
    """The O(P) ask with one block of random words against evosax's own ask on the
    Rosenbrock function (D = 5, 32 seeds): the same distribution of results, within the
    spread across seeds."""
    def rosen(u, d):
        x = 4.0 * u - 2.0
        return jnp.sum(100.0 * (x[1:] - x[:-1] ** 2) ** 2 + (1.0 - x[:-1]) ** 2)

    keys = np.asarray(batch_keys(jax.random.PRNGKey(3), 1, 32))
    data = np.zeros((32, 1))
    best = {}
    for sampler in ("fast", "evosax"):
        st = DESettings(24, 120, 120, strategy, 0.7, 0.9, sampler)
        best[sampler] = np.log10(run_de(rosen, keys, data, 5, st).best_fitness + 1e-12)
    assert abs(np.median(best["fast"]) - np.median(best["evosax"])) < 1.0


@pytest.mark.parametrize("discretisation", ["zoh", "tustin"])
def test_normal_form_fitness_equals_the_per_set_objective(logs, discretisation):
    """The DE fitness through the 16 x 16 quadratic form against the numpy reference of the
    steady objective (NaN samples, padded sets), in float64 and float32, near and far from
    the optimum."""
    from afrjax.identify.objective import steady_fitness_normal_form, steady_normal_form

    log = _with_nan(logs["ref"])
    p = PERTURBED
    spec = ObjectiveSpec("steady", discretisation)
    y_ref = np_sensor(p["K"], p["c"], p["T"], p["d"], log, discretisation)
    mask = np_settled_mask(log, 0.5)
    f_ref = 100 * np.sqrt(np.mean((log.afr_sensor[mask] - y_ref[mask]) ** 2))
    data = steady_data(log, settle_fraction=0.5)[0]
    padded = jax.tree.map(lambda x: x[1], stack_data([steady_data(logs["zoh"])[0], data]))
    nf = jax.jit(lambda prm, d: steady_fitness_normal_form(prm, steady_normal_form(prm, d, spec), d))
    truth = _truth()
    far = make_params(p["K"], p["c"], p["T"], p["d"])
    near = make_params(truth.K, truth.c, p["T"], p["d"])
    for d in (data, padded):
        assert float(nf(far, d)) == pytest.approx(f_ref, rel=1e-8)  # as the per-set form
        for prm in (far, near):
            assert float(nf(prm, d)) == pytest.approx(float(fitness(prm, d, spec)), rel=1e-10)
    d32 = steady_data(log, settle_fraction=0.5, dtype=jnp.float32)[0]
    f32 = nf(make_params(p["K"], p["c"], p["T"], p["d"], dtype=jnp.float32), d32)
    assert f32.dtype == jnp.float32 and float(f32) == pytest.approx(f_ref, rel=1e-4)


def test_equivalent_taps_and_delay_give_the_same_response():
    """Each alternative of equivalent_taps_and_delay has the same M(z) D(z) at every z, and
    the ten-parameter objective on a transient log cannot tell it from the truth."""
    from afrjax.identify.identifiability import equivalent_taps_and_delay
    from afrjax.plant.mixing import taps_response
    from afrjax.plant.sensor import delay_response

    z = np.exp(1j * np.linspace(0.1, 3.0, 7))
    n_alt = 0
    for c, d in (([0.516, 0.278, 0.132, 0.074], 2.3), ([0.6, 0.3, 0.1], 1.45), ([0.5, 0.5], 3.0)):
        for cp, dp in equivalent_taps_and_delay(c, d):
            n_alt += 1
            assert np.min(cp) >= 0 and np.sum(cp) == pytest.approx(1.0)
            np.testing.assert_allclose(np.asarray(taps_response(jnp.asarray(cp), z) * delay_response(dp, z)),
                                       np.asarray(taps_response(jnp.asarray(c), z) * delay_response(d, z)),
                                       atol=1e-10)
    assert n_alt >= 2
    assert equivalent_taps_and_delay([1.0, 0.0, 0.0, 0.0], 2.0) == []  # no mixing: unique


def test_cli_identify_several_logs_in_one_call_equal_one_by_one(logs, tmp_path, capsys):
    """``afrjax identify DIR --out OUT`` and ``afrjax identify LOG1 LOG2 ... --out OUT``: one
    params file per log, named after it, equal to what ``afrjax identify LOG --out P.json``
    writes for that log (the batch is that of ``steady_results``: no new compile); a bad log
    is one line and skipped, the others are written, the status is 2."""
    from afrjax.cli import main
    from afrjax.data.eventlog import write_event_log

    folder = tmp_path / "logs"
    folder.mkdir()
    names = {"a": "zoh", "b": "zoh_noise", "c": "small_zoh"}
    for stem, key in names.items():
        write_event_log(logs[key], folder / f"{stem}.csv")
    (folder / "bad.csv").write_text("event,cylinder\n1,x\n")
    (folder / "notes.txt").write_text("not a log")
    single = {}
    for stem in names:
        out = tmp_path / f"{stem}.json"
        assert main(["identify", str(folder / f"{stem}.csv"), "--out", str(out), *FAST]) == 0
        single[stem] = json.loads(out.read_text())
    capsys.readouterr()

    assert main(["identify", str(folder), "--out", str(tmp_path / "out"), *FAST]) == 2
    captured = capsys.readouterr()
    (line,) = [x for x in captured.err.splitlines() if x.startswith("afrjax: error:")]
    assert str(folder / "bad.csv") in line and "skipped" in line and "Traceback" not in captured.err
    assert "3 of 4 logs identified" in captured.out
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == ["a.json", "b.json", "c.json"]

    missing = tmp_path / "missing.csv"
    listed = [str(folder / f"{stem}.csv") for stem in names]
    assert main(["identify", listed[0], str(missing), *listed[1:], "--out", str(tmp_path / "out2"),
                 *FAST]) == 2
    err = capsys.readouterr().err
    assert err.count("afrjax: error:") == 1 and f"{missing}: no such file (skipped)" in err
    for stem in names:
        for out in ("out", "out2"):
            many = json.loads((tmp_path / out / f"{stem}.json").read_text())
            one = single[stem]
            assert many["source"] == one["source"] == str(folder / f"{stem}.csv")
            assert set(many) == set(one)
            np.testing.assert_allclose(many["c"], one["c"], rtol=0, atol=1e-7)
            np.testing.assert_allclose(many["K"], one["K"], rtol=0, atol=1e-7)
            assert many["fitness"] == pytest.approx(one["fitness"], rel=1e-7)
            np.testing.assert_allclose(many["std_errors"]["c"], one["std_errors"]["c"], rtol=1e-5)
            np.testing.assert_allclose(many["c_phase"], one["c_phase"], rtol=0, atol=1e-9)
    np.testing.assert_allclose(single["a"]["c"], _truth().c, atol=1e-4)  # and they are right


def test_the_identification_programs_without_fusion_emitters_polish_as_the_default_compile(monkeypatch):
    """The identification's programs compile without XLA's fusion emitters
    (:data:`afrjax._export.SMALL_PROGRAM_OPTIONS`) at levels 1 (DE) and 2 (the rest), which
    the suite's level 0 leaves out: the Levenberg-Marquardt polish of a transient log (a
    speed ramp with valve steps, noise-free) compiled so goes downhill to the optimum the
    default compile reaches. Under level 0 in the environment the option is dropped: there
    it miscompiled this polish (its first cost came out wrong, and it went uphill)."""
    from afrjax import _export
    from afrjax.identify.objective import data_spec
    from afrjax.identify.pipeline import prepare, problem
    from afrjax.identify.polish import levenberg_marquardt
    from afrjax.workflows.identify import settings_from_config, space_from_config

    cfg = load_config(["scenario=speed-ramp", "scenarios.speed_ramp.ramp_cycles=8",
                       "scenarios.speed_ramp.step_cycles=4", "sensor.noise_std=0", "mixing.deviation=air"])
    log = simulate_log(cfg)
    settings = settings_from_config(cfg, log)
    space = space_from_config(cfg, settings.layout, log)
    data, _ = prepare(log, settings)
    prob = problem(settings.layout, data_spec(settings.spec, [data]))
    u0 = jnp.full((settings.layout.dim,), 0.37)
    lm = lambda u, d: levenberg_marquardt(prob.residuals, u, d, steps=15)
    ref = jax.jit(lm)(u0, (space, data))  # the suite's compile (level 0, the emitters)
    assert float(ref.cost[-1]) < 1e-12 * float(ref.cost[0])
    for level in (1, 2):
        opts = {**_export.SMALL_PROGRAM_OPTIONS, "xla_backend_optimization_level": level}
        got = jax.jit(lm, compiler_options=opts)(u0, (space, data))
        assert float(got.cost[0]) == pytest.approx(float(ref.cost[0]), rel=1e-12)
        assert np.all(np.diff(np.asarray(got.cost)) <= 0)  # downhill only
        np.testing.assert_allclose(got.u, ref.u, atol=1e-8)
    monkeypatch.setenv("XLA_FLAGS", "--xla_force_host_platform_device_count=2 --xla_backend_optimization_level=0")
    assert _export.compile_options(_export.SMALL_PROGRAM_OPTIONS) is None
    monkeypatch.setenv("XLA_FLAGS", "--xla_force_host_platform_device_count=2")
    assert _export.compile_options(_export.SMALL_PROGRAM_OPTIONS) == _export.SMALL_PROGRAM_OPTIONS
