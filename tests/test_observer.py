"""Kalman observers: models against the event model, the filter against filterpy and a plain
numpy loop, convergence, observability, batching, gating, long float32 runs, gradients,
scores and the ``afrjax estimate`` command."""
import functools
import json
import math
import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from filterpy.kalman import KalmanFilter

from afrjax.cli import main
from afrjax.config import load_config
from afrjax.data.eventlog import read_event_log, write_event_log
from afrjax.workflows.models import observer_settings_from_config
from afrjax.config import sensor_delay_s
from afrjax.workflows.scenarios import simulate_log, true_params
from afrjax.errors import AfrjaxError, AfrjaxWarning
from afrjax.observer import (FilterInit, check_observability, constant_segments,
                             cylinder_estimates, estimate_log, estimation_errors,
                             initial_state, kalman_filter, kalman_filter_batch,
                             make_observer_model, negative_log_likelihood, phase_index,
                             settling_cycles, steady_state_filter, steady_state_gains,
                             steady_state_mask, true_cylinder_afr)
from afrjax.observer.estimate import input_steps
from afrjax.paramsfile import IdentifiedParams
from afrjax.plant.airflow import event_period_s
from afrjax.plant.event_model import EventInputs, make_params, periodic_steady_state, simulate

FO = (1, 3, 4, 2)
TS = float(event_period_s(1600.0, 4))
C_PAPER = [0.516, 0.278, 0.132, 0.074]
K_TRUE = [0.02, -0.03, 0.04, -0.01]
STEP_CYCLES = 40  # every scenario log below has 640 events: one compiled shape

_kf = jax.jit(kalman_filter, static_argnames=("cov", "unroll"))
_kfb = jax.jit(kalman_filter_batch, static_argnames=("cov", "unroll"))
_ssf = jax.jit(steady_state_filter, static_argnames=("unroll",))
_ssg = jax.jit(steady_state_gains, static_argnames=("n_events",))
_sim = jax.jit(simulate, static_argnames=("discretisation", "max_delay_events"))


@functools.lru_cache(maxsize=None)
def scenario_log(*overrides):
    cfg = load_config(["scenario=ivct-steps", f"scenarios.ivct_steps.step_cycles={STEP_CYCLES}",
                       *overrides])
    return cfg, simulate_log(cfg)


def identified(cfg, discretisation=None, c_phase=None):
    s = cfg.sensor
    return IdentifiedParams(np.asarray(cfg.mixing.c), np.asarray(true_params(cfg).K),
                            s.time_constant_s, math.nan, discretisation or s.discretisation, c_phase,
                            delay_s=sensor_delay_s(cfg))


def observer_cfg(*overrides):
    """The sensor-only augmented observer (these tests are about it), then ``overrides``."""
    return observer_settings_from_config(load_config(["observer.model=augmented", *overrides]))


def model_for(delay=2.0, disc="zoh", kind="augmented", c=C_PAPER, T=0.05, q=1e-6, r=4e-4,
              c_phase=None, dtype=None):
    p = make_params(K_TRUE, c, T, delay, dtype=dtype)
    return make_observer_model(p, jnp.asarray(TS, p.c.dtype), FO, kind=kind, discretisation=disc,
                               q=q, r=r, c_phase=c_phase)


@functools.lru_cache(maxsize=None)
def steady_cycle(ivo=(218.0, 222.0, 216.0, 224.0)):
    """Periodic steady state of the event model for per-cylinder durations (cylinder order):
    (cylinder A/F by phase, sensor reading by phase), phase p = cylinder FO[p]."""
    cyl = np.asarray(FO) - 1
    ss = periodic_steady_state(make_params(K_TRUE, C_PAPER, 0.05, 2.0),
                               EventInputs(jnp.asarray(cyl), jnp.asarray(np.asarray(ivo)[cyl]),
                                           jnp.full(4, 23.96), jnp.full(4, 1600.0)))
    return np.asarray(ss.afr_cylinder), np.asarray(ss.afr_sensor)


def noisy_readings(n_events, seed, sigma=0.02):
    """Sensor readings of the event model in periodic steady state plus white noise."""
    rng = np.random.default_rng(seed)
    return np.tile(steady_cycle()[1], n_events // 4) + sigma * rng.standard_normal(n_events)


# --- Models -------------------------------------------------------------------------------

def _true_states(L, y, k):
    X = np.stack([L[k - j] for j in range(4)], axis=1)
    return np.concatenate([X, y[k][:, None]], axis=1)


@pytest.mark.parametrize("disc,delay,c", [
    ("zoh", 2.0, C_PAPER), ("zoh", 2.5, C_PAPER), ("tustin", 1.3, C_PAPER),
    ("zoh", 0.0, [0.4, 0.25, 0.15, 0.1, 0.06, 0.04]),  # six taps, folded onto four states
])
def test_augmented_model_reproduces_event_model_in_periodic_steady_state(disc, delay, c):
    cyl = np.tile(np.asarray(FO) - 1, 12)
    ivo = np.asarray([210.0, 232.0, 228.0, 214.0])[cyl]
    inputs = EventInputs(jnp.asarray(cyl), jnp.asarray(ivo), jnp.full(48, 23.96), jnp.full(48, 1600.0))
    params = make_params(K_TRUE, c, 0.05, delay)
    tr = _sim(params, inputs, discretisation=disc, max_delay_events=12)
    L, y = np.asarray(tr.afr_cylinder), np.asarray(tr.afr_sensor)
    m = make_observer_model(params, TS, FO, discretisation=disc)
    k = np.arange(4, 48)
    Z = _true_states(L, y, k)
    np.testing.assert_allclose(Z[:-1] @ np.asarray(m.F[0]).T, Z[1:], rtol=0, atol=1e-12)
    np.testing.assert_allclose(Z @ np.asarray(m.H[0]), y[k], rtol=0, atol=0)


def np_periodic_sensor(afr_cyl, c_phase, alpha, delay, n_cycles=600):
    """Plain loop: mixture with the taps of the exhausting cylinder, zoh sensor, fractional
    delay; constant cylinder A/F, run into periodic steady state. Returns (L, y) of the last
    12 cycles."""
    n = n_cycles * 4
    cyl = np.tile(np.asarray(FO) - 1, n_cycles)
    L = np.asarray(afr_cyl)[cyl]
    u = np.array([sum(c_phase[cyl[k]][j] * L[k - j] for j in range(4)) if k >= 3 else L[k]
                  for k in range(n)])
    i, f = int(math.floor(delay)), delay - math.floor(delay)
    y = np.full(n, u[0])
    for k in range(8, n):
        ud1 = (1 - f) * u[k - i - 1] + f * u[k - i - 2]  # u(k - d - 1)
        y[k] = alpha * y[k - 1] + (1 - alpha) * ud1
    return cyl[-48:], L[-48:], y[-48:]


def test_periodic_model_reproduces_per_phase_taps():
    rng = np.random.default_rng(1)
    c_phase = rng.dirichlet(np.ones(4) * 3, size=4)
    afr = [15.0, 14.3, 15.3, 14.6]
    delay = 1.6
    cyl, L, y = np_periodic_sensor(afr, c_phase, math.exp(-TS / 0.05), delay)
    m = model_for(delay=delay, kind="periodic", c_phase=jnp.asarray(c_phase))
    assert m.F.shape == (4, 5, 5)
    k = np.arange(4, 48)
    Z = _true_states(L, y, k)
    ph = np.asarray(phase_index(m, jnp.asarray(cyl)))
    pred = np.einsum("kij,kj->ki", np.asarray(m.F)[ph[k[1:]]], Z[:-1])
    np.testing.assert_allclose(pred, Z[1:], rtol=0, atol=1e-11)
    # with equal rows it is the augmented model on every phase
    m_eq = model_for(delay=delay, kind="periodic", c_phase=jnp.tile(jnp.asarray(C_PAPER), (4, 1)))
    np.testing.assert_allclose(m_eq.F, jnp.broadcast_to(model_for(delay=delay).F, (4, 5, 5)), atol=1e-15)


# --- The filter against references --------------------------------------------------------

def np_kalman(model, y, phase, m0, P0, q_event, gate=0.0, reset_n=4, window=4):
    """Plain numpy Kalman loop: standard-form update, gating with bursts and inflation."""
    F_t, H_t, Q, R = (np.asarray(x, float) for x in model)
    m, P = np.array(m0, float), np.array(P0, float)
    n_burst = n_clean = n_rej = 0
    out = {"mean": [], "cov": [], "v": [], "S": [], "acc": []}
    for k, yk in enumerate(y):
        F, H = F_t[phase[k]], H_t[phase[k]]
        m = F @ m
        P = F @ P @ F.T + Q
        P[0, 0] += q_event[k]
        v, S, acc = math.nan, H @ P @ H + R, False
        if not math.isnan(yk):
            v = yk - H @ m
            passes = gate <= 0 or v * v <= gate * S
            if not passes and n_burst >= reset_n:
                P = P * max(1.0, (v * v - gate * R) / (gate * (S - R)))
                S = H @ P @ H + R
                passes = True
            if passes:
                acc = True
                n_clean += 1
                if n_clean >= window:
                    n_burst = 0
                K = P @ H / S
                m = m + K * v
                P = P - np.outer(K, H @ P)
                P = 0.5 * (P + P.T)
            else:
                n_burst, n_clean, n_rej = n_burst + 1, 0, n_rej + 1
        for key, val in zip(out, (m.copy(), P.copy(), v, S, acc)):
            out[key].append(val)
    return {k: np.asarray(v) for k, v in out.items()}, n_rej


@pytest.fixture(scope="module")
def ref_data():
    y = noisy_readings(120, seed=3)
    y[[7, 40, 41, 90]] = np.nan
    q_event = np.zeros(120)
    q_event[[20, 60]] = 0.5
    return y, q_event


@pytest.mark.parametrize("kind", ["augmented", "periodic"])
def test_filter_matches_filterpy(ref_data, kind):
    y, q_event = ref_data
    c_phase = jnp.asarray([[0.55, 0.25, 0.12, 0.08], [0.5, 0.3, 0.14, 0.06],
                           [0.52, 0.28, 0.12, 0.08], [0.45, 0.3, 0.15, 0.1]])
    m = model_for(delay=2.3, kind=kind, c_phase=c_phase, q=1e-4)
    cyl = np.tile(np.asarray(FO) - 1, 30)
    ph = np.asarray(phase_index(m, jnp.asarray(cyl)))
    init = initial_state(m, jnp.asarray(y), 4)
    res = _kf(m, jnp.asarray(y), jnp.asarray(ph), init, q_event=jnp.asarray(q_event), cov="full")

    kf = KalmanFilter(dim_x=5, dim_z=1)
    kf.x = np.asarray(init.mean)[:, None]
    kf.P = np.asarray(init.cov).copy()
    kf.R = np.array([[float(m.R)]])
    e00 = np.zeros((5, 5))
    e00[0, 0] = 1.0
    means, covs = [], []
    for k in range(len(y)):
        kf.F = np.asarray(m.F[ph[k]])
        kf.Q = np.asarray(m.Q) + q_event[k] * e00
        kf.predict()
        kf.update(None if np.isnan(y[k]) else np.array([[y[k]]]), H=np.asarray(m.H[ph[k]])[None, :])
        means.append(kf.x[:, 0].copy())
        covs.append(kf.P.copy())
    np.testing.assert_allclose(res.mean, np.asarray(means), rtol=0, atol=1e-9)
    np.testing.assert_allclose(res.cov, np.asarray(covs), rtol=0, atol=1e-9)
    # a NaN sample skips the update: the filtered state is the prediction
    for k in (7, 40, 41, 90):
        F = np.asarray(m.F[ph[k]])
        np.testing.assert_allclose(res.mean[k], F @ np.asarray(res.mean[k - 1]), atol=1e-12)
        np.testing.assert_allclose(res.cov[k], F @ np.asarray(res.cov[k - 1]) @ F.T
                                   + np.asarray(m.Q) + q_event[k] * e00, atol=1e-12)
        assert not bool(res.accepted[k]) and np.isnan(res.innovation[k])
    assert int(np.sum(~np.asarray(res.accepted))) == 4 and int(res.n_rejected) == 0


@pytest.fixture(scope="module")
def outlier_data():
    y = noisy_readings(640, seed=5)
    outliers = np.array([50, 131, 222, 303, 418, 529])
    y_out = y.copy()
    y_out[outliers] += np.array([1.5, -1.2, 2.0, 1.0, -1.5, 1.8])
    y_out[[70, 71, 300]] = np.nan
    return y, y_out, outliers


def test_filter_matches_numpy_loop_with_gating(outlier_data):
    _, y, _ = outlier_data
    m = model_for(q=1e-5)
    ph = np.zeros(len(y), int)
    q_event = np.zeros(len(y))
    q_event[[100, 101]] = 1.0
    init = initial_state(m, jnp.asarray(y), 4)
    res = _kf(m, jnp.asarray(y), jnp.asarray(ph), init, q_event=jnp.asarray(q_event),
              gate_chi2=16.0, cov="diag")
    ref, n_rej = np_kalman(m, y, ph, init.mean, init.cov, q_event, gate=16.0)
    np.testing.assert_allclose(res.mean, ref["mean"], rtol=0, atol=1e-9)
    np.testing.assert_allclose(res.cov, np.diagonal(ref["cov"], axis1=1, axis2=2), rtol=0, atol=1e-9)
    np.testing.assert_allclose(res.innovation, ref["v"], rtol=0, atol=1e-9)
    np.testing.assert_allclose(res.innovation_var, ref["S"], rtol=1e-9)
    np.testing.assert_array_equal(res.accepted, ref["acc"])
    assert int(res.n_rejected) == n_rej > 0


def test_gating_rejects_and_counts_outliers(outlier_data):
    clean, y, outliers = outlier_data
    m = model_for(q=1e-5)
    ph = jnp.zeros(len(y), jnp.int32)
    init = initial_state(m, jnp.asarray(clean), 4)
    base = _kf(m, jnp.asarray(clean), ph, init, gate_chi2=16.0, cov="diag")
    gated = _kf(m, jnp.asarray(y), ph, init, gate_chi2=16.0, cov="diag")
    plain = _kf(m, jnp.asarray(y), ph, init, gate_chi2=0.0, cov="diag")
    assert int(base.n_rejected) == 0
    assert int(gated.n_rejected) == len(outliers)
    rejected = np.nonzero(np.isfinite(y) & ~np.asarray(gated.accepted))[0]
    np.testing.assert_array_equal(rejected, outliers)
    dev_gated = np.max(np.abs(np.asarray(gated.mean - base.mean)[:, :4]))
    dev_plain = np.max(np.abs(np.asarray(plain.mean - base.mean)[:, :4]))
    assert dev_gated < 0.05 < dev_plain


# --- Convergence and observability ----------------------------------------------------------

def segment_ends(log):
    return [stop - 1 for _, stop in constant_segments(log.ivo_duration_deg, log.fuel_mg, 4)]


def test_augmented_zoh_converges_to_true_afr_noise_free():
    cfg, log = scenario_log("sensor.noise_std=0", "sensor.delay_events=2.3")
    est = estimate_log(log, identified(cfg), observer_cfg("observer.r=1e-10"))
    assert est.observability.rank == 5
    true = true_cylinder_afr(log.afr_cylinder, log.cylinder, 4)
    ends = segment_ends(log)
    assert len(ends) == 4
    rel = np.abs(est.afr_est[ends] - true[ends]) / true[ends]
    assert rel.max() < 1e-6
    # the gate (with its burst reset) does not lock the filter out at the steps (q_step off,
    # so that the steps surprise the filter and the gate rejects)
    gated = estimate_log(log, identified(cfg), observer_cfg("observer.r=1e-10", "observer.gate_chi2=16",
                                                            "observer.q_step=0"))
    assert int(gated.result.n_rejected) > 0
    assert np.max(np.abs(gated.afr_est[ends] - true[ends]) / true[ends]) < 1e-6


def test_tustin_hides_the_alternating_pattern():
    cfg, log = scenario_log("sensor.noise_std=0", "sensor.discretisation=tustin")
    with pytest.warns(AfrjaxWarning, match=r"rank 4 of 5.*\[\+1\.00 -1\.00 -1\.00 \+1\.00\].*"
                                           r"cylinders 1,4 against 2,3, alternating in firing order"):
        est = estimate_log(log, identified(cfg), observer_cfg("observer.r=1e-10", "observer.q_step=0"))
    np.testing.assert_allclose(est.observability.patterns, [[1, -1, -1, 1]], atol=1e-8)
    pattern = np.array([1.0, -1.0, -1.0, 1.0]) / 2
    true = true_cylinder_afr(log.afr_cylinder, log.cylinder, 4)
    ends = segment_ends(log)
    # the hidden component stays at its initial value (none: all cylinders start equal) ...
    np.testing.assert_allclose(est.afr_est[ends] @ pattern, 0.0, atol=1e-9)
    assert np.max(np.abs(true[ends] @ pattern)) > 0.1  # ... although the truth has one
    # ... while everything the sensor can see converges
    err = est.afr_est[ends] - true[ends]
    seen = err - np.outer(err @ pattern, pattern)
    assert np.max(np.abs(seen) / true[ends]) < 1e-6


def test_observability_of_the_models():
    with warnings.catch_warnings():
        warnings.simplefilter("error", AfrjaxWarning)
        assert check_observability(model_for(), FO, 4).rank == 5
        assert check_observability(model_for(kind="paper"), FO, 4).rank == 4
    # linear interpolation of a half-event delay, 0.5 (1 + z^-1), has Tustin's zero at -1
    assert check_observability(model_for(delay=2.5), FO, 4, warn=False).rank == 4
    assert check_observability(model_for(delay=2.4), FO, 4, warn=False).rank == 5
    rep = check_observability(model_for(disc="tustin"), (1, 2, 3, 4), 4, warn=False)
    assert rep.rank == 4
    np.testing.assert_allclose(rep.patterns, [[1, -1, 1, -1]], atol=1e-8)
    # a mixture that cancels the z = -1 harmonic hides the same pattern in the paper model
    rep = check_observability(model_for(kind="paper", c=[0.25, 0.25, 0.25, 0.25]), FO, 4, warn=False)
    assert rep.rank == 1 and rep.patterns.shape == (3, 4)


# --- Batching, long runs, gradients -----------------------------------------------------------

def test_vmap_over_1000_logs_equals_a_loop():
    n_logs, n = 1000, 24
    rng = np.random.default_rng(0)
    Y = np.tile(noisy_readings(n, 0, sigma=0.0), (n_logs, 1)) + 0.02 * rng.standard_normal((n_logs, n))
    Y[::7, 5] = np.nan
    m = model_for(q=1e-4)
    ph = jnp.zeros(n, jnp.int32)
    Yj = jnp.asarray(Y)
    inits = jax.vmap(lambda y: initial_state(m, y, 4))(Yj)
    vm = jax.jit(jax.vmap(lambda y, i: kalman_filter(m, y, ph, i, gate_chi2=9.0)))(Yj, inits)
    batch = _kfb(m, Yj, ph, inits, gate_chi2=9.0, cov="diag")
    means, covs, n_rej = np.empty((n_logs, n, 5)), np.empty((n_logs, n, 5)), np.empty(n_logs)
    m0, P0 = np.asarray(inits.mean), np.asarray(inits.cov)
    for b in range(n_logs):  # one log at a time
        one = _kf(m, Y[b], ph, FilterInit(m0[b], P0[b]), gate_chi2=9.0, cov="diag")
        means[b], covs[b], n_rej[b] = one.mean, one.cov, one.n_rejected
    np.testing.assert_allclose(vm.mean, means, rtol=0, atol=1e-11)
    np.testing.assert_allclose(vm.cov, covs, rtol=0, atol=1e-11)
    np.testing.assert_array_equal(vm.n_rejected, n_rej)
    assert n_rej.max() > 0
    np.testing.assert_allclose(batch.mean, vm.mean, rtol=0, atol=1e-11)
    np.testing.assert_allclose(batch.cov, vm.cov, rtol=0, atol=1e-11)
    np.testing.assert_array_equal(batch.n_rejected, vm.n_rejected)
    np.testing.assert_array_equal(batch.accepted, vm.accepted)
    # logs sharing one sampling pattern: the covariance runs once, the result is the same
    shared = FilterInit(inits.mean, inits.cov[0])
    Yc = jnp.asarray(np.where(np.isnan(Y), 14.7, Y))
    mask = jnp.ones(n, bool).at[5].set(False)
    a = _kfb(m, Yc, ph, shared, mask=mask, cov="diag")
    b = _kfb(m, Yc.at[:, 5].set(jnp.nan), ph, shared, cov="diag")
    np.testing.assert_allclose(a.mean, b.mean, rtol=0, atol=1e-11)
    np.testing.assert_allclose(a.cov, b.cov, rtol=0, atol=1e-11)
    # the steady-state filter, batched and one by one
    gains = _ssg(m, jnp.zeros(1, jnp.int32), n_events=2000)
    ssb = _ssf(m, gains, Yj, ph, inits.mean)
    for b in range(0, n_logs, 97):
        one = _ssf(m, gains, Y[b], ph, m0[b])
        np.testing.assert_allclose(ssb.mean[b], one.mean, rtol=0, atol=1e-11)


def test_vmap_over_parameters_equals_a_loop():
    y = jnp.asarray(noisy_readings(120, seed=2))
    ph = jnp.zeros(120, jnp.int32)

    def nll(T, delay):
        m = model_for(delay=delay, T=T)
        return negative_log_likelihood(m, y, ph, initial_state(m, y, 4))

    Ts = jnp.linspace(0.02, 0.1, 12)
    ds = jnp.linspace(0.5, 3.5, 12)
    batched = jax.jit(jax.vmap(nll))(Ts, ds)
    one = jax.jit(nll)
    np.testing.assert_allclose(batched, [one(T, d) for T, d in zip(Ts, ds)], rtol=1e-12)


def test_negative_log_likelihood_gradient_matches_finite_differences(ref_data):
    y, _ = ref_data  # with NaN samples: the gradient must stay finite
    yj = jnp.asarray(y)
    ph = jnp.zeros(len(y), jnp.int32)

    def nll(theta):
        T, delay, c1 = theta
        c = jnp.concatenate([c1[None], (1 - c1) * jnp.asarray([0.278, 0.132, 0.074]) / 0.484])
        m = model_for(delay=delay, T=T, c=c, q=1e-5)
        return negative_log_likelihood(m, yj, ph, initial_state(m, yj, 4))

    theta = jnp.asarray([0.05, 2.3, 0.516])
    g = jax.jit(jax.grad(nll))(theta)
    assert np.all(np.isfinite(g))
    f = jax.jit(nll)
    for i, h in enumerate([1e-6, 1e-6, 1e-6]):
        e = jnp.zeros(3).at[i].set(h)
        fd = (f(theta + e) - f(theta - e)) / (2 * h)
        np.testing.assert_allclose(g[i], fd, rtol=1e-5)


def test_million_events_float32_stay_positive_definite():
    p32 = make_params(K_TRUE, C_PAPER, 0.05, 2.0, dtype=jnp.float32)
    m = make_observer_model(p32, jnp.float32(TS), FO, q=1e-6, r=4e-4)
    cyl = np.asarray(FO) - 1
    afr_phase, sensor_phase = steady_cycle((210.0, 232.0, 228.0, 214.0))
    n = 1_000_000
    rng = np.random.default_rng(7)
    y = (np.tile(sensor_phase, n // 4) + 0.02 * rng.standard_normal(n)).astype(np.float32)
    y = jnp.asarray(y)
    ph = jnp.zeros(n, jnp.int32)
    init = initial_state(m, y, 4)
    res = _kf(m, y, ph, init, cov="diag")
    assert res.mean.dtype == jnp.float32
    assert np.all(np.isfinite(np.asarray(res.mean)))
    assert np.min(np.asarray(res.cov)) > 0  # variances stay positive at every event
    assert np.min(np.asarray(res.innovation_var)) >= float(m.R) * (1 - 1e-6)
    P = np.asarray(res.final.cov, dtype=np.float64)
    np.testing.assert_array_equal(P, P.T)
    assert np.linalg.eigvalsh(P).min() > 0
    est, _ = cylinder_estimates(res.mean[-4:], jnp.asarray(cyl), FO)
    truth = afr_phase[np.argsort(cyl)]
    assert np.max(np.abs(np.asarray(est) - truth) / truth) < 5e-3
    # the steady-state filter on the same data ends at the same estimate
    gains = _ssg(m, jnp.zeros(1, jnp.int32))
    assert float(gains.change) < 1e-5  # float32
    ss_res = _ssf(m, gains, y, ph, init.mean)
    np.testing.assert_allclose(ss_res.mean[-1], res.mean[-1], rtol=1e-4)


@pytest.mark.parametrize("q", [1e-6, 1e-4])
def test_doubling_gains_match_the_iterated_recursion(q):
    m = model_for(delay=2.3, q=q)
    # the same model as "periodic" with equal rows goes through the event-by-event recursion
    mp = model_for(delay=2.3, q=q, kind="periodic", c_phase=jnp.tile(jnp.asarray(C_PAPER), (4, 1)))
    g = _ssg(m, jnp.zeros(1, jnp.int32))
    gp = _ssg(mp, jnp.asarray(np.asarray(FO) - 1), n_events=40000)
    assert float(g.change) < 1e-12 and float(gp.change) < 1e-9
    np.testing.assert_allclose(jnp.broadcast_to(g.gain, gp.gain.shape), gp.gain, rtol=0, atol=1e-10)
    np.testing.assert_allclose(jnp.broadcast_to(g.cov, gp.cov.shape), gp.cov, rtol=0, atol=1e-12)


def test_steady_state_path_matches_the_full_filter_on_a_stationary_log():
    cfg = load_config(["scenario=identification", "scenarios.identification.n_sets=1",
                       f"scenarios.identification.set_cycles={4 * STEP_CYCLES}"])
    log = simulate_log(cfg)
    full = estimate_log(log, identified(cfg), observer_cfg("observer.q=1e-3"))
    fixed = estimate_log(log, identified(cfg), observer_cfg("observer.q=1e-3", "observer.steady_state=true"))
    np.testing.assert_allclose(fixed.afr_est[-8:], full.afr_est[-8:], rtol=1e-7)
    np.testing.assert_allclose(fixed.result.cov[-1], full.result.cov[-1], rtol=1e-6)


def test_speed_varying_log_uses_one_model_per_event():
    cfg = load_config(["scenario=speed-sweep", "sensor.noise_std=0",
                       f"scenarios.speed_sweep.cycles_per_speed={STEP_CYCLES}"])
    log = simulate_log(cfg)
    est = estimate_log(log, identified(cfg), observer_cfg("observer.r=1e-10"))
    assert est.model.F.shape == (log.n_events, 5, 5)
    true = true_cylinder_afr(log.afr_cylinder, log.cylinder, 4)
    ends = [stop - 1 for _, stop in constant_segments(log.ivo_duration_deg, log.fuel_mg, 4, log.set)]
    assert len(ends) == 4
    assert np.max(np.abs(est.afr_est[ends] - true[ends]) / true[ends]) < 1e-6
    with pytest.raises(AfrjaxError, match="constant speed"):
        estimate_log(log, identified(cfg), observer_cfg("observer.steady_state=true"))


# --- Mapping and scores --------------------------------------------------------------------

def test_cylinder_estimates_follow_the_firing_order():
    rng = np.random.default_rng(4)
    mean = rng.standard_normal((13, 5))
    cyl = np.asarray(FO)[(np.arange(13) + 2) % 4] - 1  # the log starts at cylinder 4
    est, exh = cylinder_estimates(jnp.asarray(mean), jnp.asarray(cyl), FO)
    ref = np.empty((13, 4))
    for k in range(13):
        pos = FO.index(cyl[k] + 1)
        for j in range(4):  # state j holds the cylinder that exhausted j events back
            ref[k, FO[(pos - j) % 4] - 1] = mean[k, j]
    np.testing.assert_array_equal(est, ref)
    np.testing.assert_array_equal(exh, ref[np.arange(13), cyl])


def test_segments_masks_truth_and_settling():
    _, log = scenario_log()
    seg = constant_segments(log.ivo_duration_deg, log.fuel_mg, 4)
    n = 4 * STEP_CYCLES
    assert seg == [(0, n), (n, 2 * n), (2 * n, 3 * n), (3 * n, 4 * n)]
    mask = steady_state_mask(seg, log.n_events)
    assert mask.sum() == log.n_events // 2 and mask[n // 2:n].all() and not mask[:n // 2].any()
    steps = input_steps(log.ivo_duration_deg, log.fuel_mg, 4)
    assert set(np.nonzero(steps)[0]) <= {s + j for s, _ in seg[1:] for j in range(4)}
    true = true_cylinder_afr(log.afr_cylinder, log.cylinder, 4)
    for k in range(4, log.n_events):
        for c in range(1, 5):
            last = max(i for i in range(k + 1) if log.cylinder[i] == c)
            assert true[k, c - 1] == log.afr_cylinder[last]
    err = np.full(40, 0.5)
    err[12:] = 0.001
    err[30] = 0.02
    assert list(settling_cycles(err, [(0, 20), (20, 40)], 4, 0.01)) == [3.0, 3.0]
    assert math.isnan(settling_cycles(np.full(8, 0.5), [(0, 8)], 4, 0.01)[0])
    perfect = estimation_errors(true, log.afr_cylinder, log)
    assert perfect.steady_max == perfect.overall_max == 0 and perfect.steady_max_vs_mean < 1e-14
    off = estimation_errors(true * 1.002, log.afr_cylinder, log)  # 0.2 % everywhere
    np.testing.assert_allclose([off.steady_max, off.steady_max_vs_mean, off.overall_max], 0.002)
    assert off.steady_max_exhausting == 0


# --- Config and command line -----------------------------------------------------------------

@pytest.mark.parametrize("override,key", [
    ("observer.model=kalman", "observer.model"), ("observer.r=0", "observer.r"),
    ("observer.q=-1e-3", "observer.q"), ("observer.gate_chi2=-1", "observer.gate_chi2"),
    ("observer.init_samples=0", "observer.init_samples"), ("observer.settle_tol=2", "observer.settle_tol"),
])
def test_bad_observer_config_is_one_line(override, key):
    with pytest.raises(AfrjaxError) as exc:
        load_config([override])
    assert key in str(exc.value) and "\n" not in str(exc.value)


@pytest.fixture(scope="module")
def cli_files(tmp_path_factory):
    d = tmp_path_factory.mktemp("est")
    log = d / "log.csv"
    assert main(["simulate", "--out", str(log), "scenario=ivct-steps",
                 f"scenarios.ivct_steps.step_cycles={STEP_CYCLES}"]) == 0
    params = d / "params.json"
    params.write_text(json.dumps({"c": C_PAPER, "K": K_TRUE, "time_constant_s": 0.05,
                                  "delay_events": 2.0, "discretisation": "zoh", "fitness": 0.1}))
    return d, log, params


def test_estimate_command_writes_estimates_and_scores(cli_files, capsys):
    d, log_path, params = cli_files
    out = d / "est.csv"
    assert main(["estimate", str(log_path), "--params", str(params), "--out", str(out),
                 "observer.gate_chi2=16"]) == 0
    printed = capsys.readouterr().out
    assert "steady state" in printed and "overall" in printed
    lines = [ln for ln in out.read_text().splitlines() if not ln.startswith("#")]
    header = lines[0].split(",")
    assert header == ["event", "cylinder", "afr_est_1", "afr_est_2", "afr_est_3", "afr_est_4",
                      "afr_cylinder_est", "afr_cylinder"]
    table = np.array([[float(x) for x in ln.split(",")] for ln in lines[1:]])
    log = read_event_log(log_path)
    est = estimate_log(log, identified(load_config([]), "zoh"), observer_cfg("observer.gate_chi2=16"))
    np.testing.assert_array_equal(table[:, 0], np.arange(log.n_events))
    np.testing.assert_array_equal(table[:, 1], log.cylinder)
    np.testing.assert_allclose(table[:, 2:6], est.afr_est, rtol=1e-15)
    np.testing.assert_allclose(table[:, 6], est.afr_cylinder_est, rtol=1e-15)
    np.testing.assert_allclose(table[:, 7], log.afr_cylinder, rtol=1e-15)
    score = estimation_errors(est.afr_est, est.afr_cylinder_est, log)
    assert f"steady state {100 * score.steady_max:.3f} %" in printed
    # a log without the truth: no afr_cylinder column, no scores
    bare = d / "bare.csv"
    from dataclasses import replace
    write_event_log(replace(log, afr_cylinder=None), bare)
    out2 = d / "est2.csv"
    assert main(["estimate", str(bare), "--params", str(params), "--out", str(out2)]) == 0
    assert "steady state" not in capsys.readouterr().out
    assert "afr_cylinder," not in out2.read_text() and out2.read_text().count("afr_cylinder_est") == 1


def test_estimate_refuses_to_overwrite_before_the_work(cli_files, capsys):
    d, log_path, params = cli_files
    out = d / "existing.csv"
    out.write_text("keep me\n")
    # the output is checked first: even a missing log is not read
    assert main(["estimate", str(d / "missing.csv"), "--params", str(params), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "exists; pass --force" in err and err.count("\n") == 1
    assert out.read_text() == "keep me\n"
    assert main(["estimate", str(log_path), "--params", str(params), "--out", str(out), "--force"]) == 0
    assert out.read_text().startswith("# afrjax: cylinder A/F estimates")


@pytest.mark.parametrize("change,message", [
    ({"drop": "delay_events"}, "missing key 'delay_s'"),
    ({"K": [0.01, 0.02, 0.0]}, "'K' has 3 entries"),
    ({"c": [0.5, 0.3, 0.1, 0.05]}, "must sum to 1"),
    ({"time_constant_s": -0.05}, "'time_constant_s' must be positive"),
    ({"c_phase": [[0.5, 0.5]]}, "'c_phase' must have one row"),
    ({"discretisation": "euler"}, "'discretisation' must be"),
])
def test_malformed_params_give_one_line_errors(cli_files, capsys, change, message):
    d, log_path, _ = cli_files
    obj = {"c": C_PAPER, "K": K_TRUE, "time_constant_s": 0.05, "delay_events": 2.0,
           "discretisation": "zoh"}
    obj.pop(change.pop("drop", None), None)
    obj.update(change)
    bad = d / "bad.json"
    bad.write_text(json.dumps(obj))
    out = d / "never.csv"
    assert main(["estimate", str(log_path), "--params", str(bad), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert message in err and err.count("\n") == 1 and "Traceback" not in err
    assert not out.exists()


@pytest.mark.parametrize("cov", ["full", "diag", "none"])
def test_the_two_pass_filter_of_one_log_equals_the_one_pass_filter(cov):
    """Without the gate, one log's covariances run in a loop of their own and the means in a
    second one (kalman._two_pass). Reference: the one-pass filter, reached through a gate that
    accepts every sample (chi2 threshold 1e300). Missing samples, per-phase models (the
    periodic kind), and process-noise steps of every form (per event, per state, per
    covariance); the gate given as a number (a static choice) and traced (lax.cond)."""
    n_events = 240
    rng = np.random.default_rng(7)
    y = 14.6 + 0.3 * rng.standard_normal(n_events)
    y[[5, 6, 100]] = np.nan
    for kind, c_phase in (("augmented", None), ("periodic", np.tile(C_PAPER, (4, 1)) + 0.01 * np.eye(4))):
        model = model_for(kind=kind, c_phase=c_phase)
        n = model.F.shape[-1]
        phase = jnp.asarray(np.arange(n_events) % model.F.shape[0], jnp.int32)
        init = initial_state(model, jnp.asarray(y[4:]), 4)
        steps = np.zeros(n_events)
        steps[[40, 41, 120]] = 0.5
        per_state = np.outer(steps, np.linspace(1.0, 0.2, n))
        per_cov = per_state[:, :, None] * np.eye(n)[None] + 0.01 * steps[:, None, None]
        for q in (None, steps, per_state, per_cov):
            q = None if q is None else jnp.asarray(q)
            ref = kalman_filter(model, y, phase, init, q_event=q, cov=cov, gate_chi2=1e300)
            fixed = kalman_filter(model, y, phase, init, q_event=q, cov=cov)
            traced = jax.jit(lambda g: kalman_filter(model, y, phase, init, q_event=q, cov=cov, gate_chi2=g))(0.0)
            for got in (fixed, traced):
                for name in ("mean", "cov", "innovation", "innovation_var"):
                    a, b = getattr(got, name), getattr(ref, name)
                    if a is None:
                        assert b is None
                        continue
                    np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-12, atol=1e-12)
                np.testing.assert_array_equal(got.accepted, ref.accepted)
                assert int(got.n_rejected) == int(ref.n_rejected) == 0
                np.testing.assert_allclose(got.final.cov, ref.final.cov, rtol=1e-12, atol=1e-14)
                np.testing.assert_allclose(got.final.mean, ref.final.mean, rtol=1e-12, atol=1e-12)


def _np_spectral_radius(M, n_burn=20000, n_power=20000):
    """The spectral radius of ``M`` by power iteration on a random start (numpy loop): the
    mean growth per step once the faster modes have died out."""
    x = np.random.default_rng(0).standard_normal(M.shape[0])
    log_growth = 0.0
    for k in range(n_burn + n_power):
        x = M @ x
        s = np.linalg.norm(x)
        if k >= n_burn:
            log_growth += math.log(s)
        x /= s
    return math.exp(log_growth / n_power)


def test_fixed_gain_settling_is_the_slowest_mode_of_the_closed_loop():
    """The settling time of the fixed-gain filter against an independent numpy power
    iteration of its error recursion ``e <- (I - K H) F e``, for one phase and for a
    periodic model's cycle."""
    from afrjax.observer.steady_state import fixed_gain_settling_events

    for m, phases in ((model_for(delay=2.3), [0]), (model_for(delay=2.3, kind="periodic",
                                                              c_phase=jnp.tile(jnp.asarray(C_PAPER), (4, 1))),
                                                    list(np.asarray(FO) - 1))):
        g = _ssg(m, jnp.asarray(phases, jnp.int32), n_events=40000)
        F, H, K = (np.asarray(x)[phases] for x in (m.F, m.H, g.gain))
        M = np.eye(5)
        for Fp, Hp, Kp in zip(F, H, K):
            M = (np.eye(5) - np.outer(Kp, Hp)) @ Fp @ M
        rho = _np_spectral_radius(M)
        n = fixed_gain_settling_events(F, H, K)
        assert n == pytest.approx(len(phases) * math.log(0.01) / math.log(rho), rel=2e-3)
        assert 100 < n < 1e6  # q = 1e-6: slow, but it settles


def test_fixed_gains_on_a_log_with_steps_warn_that_they_do_not_settle(tmp_path):
    """observer.steady_state=true on the ivct-steps log (60-cycle windows): one warning that
    names the fixed gains' settling and the windows, instead of the outlier hint (the gate
    would reject the very samples that say the cylinders moved); a hold longer than the
    settling stays silent, and so does the full filter."""
    cfg = load_config(["scenario=ivct-steps"])
    log = simulate_log(cfg)
    params = identified(cfg)

    def caught(ocfg, lg):
        with warnings.catch_warnings(record=True) as w:
            warnings.simplefilter("always")
            est = estimate_log(lg, params, ocfg)
        return est, [str(x.message) for x in w if issubclass(x.category, AfrjaxWarning)]

    fixed, msgs = caught(observer_cfg("observer.model=augmented", "observer.steady_state=true"), log)
    settle = [m for m in msgs if "do not settle" in m]
    assert len(settle) == 1 and "\n" not in settle[0], msgs
    assert "all 4 of the log's windows of constant inputs (the longest 60 cycles)" in settle[0], settle
    assert not [m for m in msgs if "gate_chi2" in m], msgs
    full, msgs = caught(observer_cfg("observer.model=augmented"), log)
    assert not [m for m in msgs if "do not settle" in m], msgs
    err = lambda e: estimation_errors(e.afr_est, e.afr_cylinder_est, log).steady_max
    assert err(fixed) > 10 * err(full)  # what the warning is about
    hold = simulate_log(load_config(["scenario=ivct-steps", "scenarios.ivct_steps.ivo_step_offsets_deg=[[0,0,0,0]]",
                                     "scenarios.ivct_steps.step_cycles=1200"]))
    _, msgs = caught(observer_cfg("observer.model=augmented", "observer.steady_state=true"), hold)
    assert not [m for m in msgs if "do not settle" in m], msgs
