"""The event model (eqs. 1-12) against an independent numpy loop, closed forms and FD."""
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from afrjax.plant import airflow, mixing, sensor
from afrjax.plant.event_model import (EventInputs, make_params, periodic_steady_state,
                                      simulate, transfer_function)

from _reference import np_simulate

N_EVENTS = 96
FO = np.array([1, 3, 4, 2]) - 1
COEFFS = airflow.PAPER_AIRFLOW_COEFFS
sim = jax.jit(simulate, static_argnames=("discretisation", "max_delay_events", "initial"))


def make_inputs(seed, n=N_EVENTS, vary_speed=False, dtype=np.float64):
    rng = np.random.default_rng(seed)
    cyl = np.tile(FO, n // 4)
    ivo = rng.uniform(205, 235, n)
    fuel = rng.uniform(22.0, 26.0, n)
    speed = rng.uniform(1500, 1700, n) if vary_speed else np.full(n, 1600.0)
    return (cyl, ivo, fuel, speed), EventInputs(jnp.asarray(cyl, jnp.int32), jnp.asarray(ivo, dtype),
                                                 jnp.asarray(fuel, dtype), jnp.asarray(speed, dtype))


TRUE = dict(K=[0.02, -0.03, 0.04, -0.01], c=[0.516, 0.278, 0.132, 0.074], T=0.05)


def test_air_charge_at_paper_point():
    # Kbar at 1600 rpm, 4 cylinders: 1e6/3600 * 120/6400 mg per kg/h; eq. 8 at 220 deg CA.
    flow = -0.0000209 * 220**3 + 0.00444 * 220**2 + 0.31 * 220 + 7.0848
    assert float(airflow.airflow_kg_h(220.0, COEFFS)) == pytest.approx(flow, rel=1e-12)
    assert float(airflow.air_charge_mg(220.0, 0.0, COEFFS, 1600.0)) == pytest.approx(
        flow * 1e6 / (30 * 1600 * 4), rel=1e-12)
    assert 350 < float(airflow.air_charge_mg(220.0, 0.0, COEFFS, 1600.0)) < 355
    # the cubic's maximum: the larger root of its derivative 3 a x^2 + 2 b x + c (a < 0)
    a, b, c, _ = COEFFS
    peak = (-2 * b - np.sqrt(4 * b * b - 12 * a * c)) / (6 * a)
    assert airflow.airflow_peak_deg(COEFFS) == pytest.approx(peak, rel=1e-9)
    d = np.linspace(150, 250, 11)
    fd = (airflow.airflow_kg_h(d + 1e-4, COEFFS) - airflow.airflow_kg_h(d - 1e-4, COEFFS)) / 2e-4
    np.testing.assert_allclose(airflow.airflow_slope(d, COEFFS), fd, rtol=1e-6)


@pytest.mark.parametrize("disc", ["zoh", "tustin"])
@pytest.mark.parametrize("delay", [0.0, 2.0, 2.37])
def test_simulate_matches_numpy_loop(disc, delay):
    raw, inputs = make_inputs(1, vary_speed=True)
    p = make_params(TRUE["K"], TRUE["c"], TRUE["T"], delay)
    trace = sim(p, inputs, discretisation=disc)
    L, m, y = np_simulate(TRUE["K"], TRUE["c"], TRUE["T"], delay, COEFFS, 1600.0, *raw, disc)
    np.testing.assert_allclose(trace.afr_cylinder, L, rtol=1e-12)
    np.testing.assert_allclose(trace.afr_mix, m, rtol=1e-12)
    np.testing.assert_allclose(trace.afr_sensor, y, rtol=0, atol=1e-10)


def test_float32_matches_float64_reference():
    raw, inputs32 = make_inputs(2, dtype=np.float32)
    p32 = make_params(TRUE["K"], TRUE["c"], TRUE["T"], 2.37, dtype=jnp.float32)
    trace = sim(p32, inputs32, discretisation="zoh")
    assert trace.afr_sensor.dtype == jnp.float32
    _, _, y = np_simulate(TRUE["K"], TRUE["c"], TRUE["T"], 2.37, COEFFS, 1600.0, *raw, "zoh")
    np.testing.assert_allclose(np.asarray(trace.afr_sensor, float), y, rtol=1e-5)


@pytest.mark.parametrize("disc", ["zoh", "tustin"])
def test_closed_form_steady_state_matches_long_simulation(disc):
    n = 400
    rng = np.random.default_rng(3)
    d4 = rng.uniform(205, 235, 4)
    cyl = np.tile(FO, n // 4)
    inputs = EventInputs(jnp.asarray(cyl, jnp.int32), jnp.asarray(d4[cyl]), jnp.full(n, 24.0),
                         jnp.full(n, 1600.0))
    p = make_params(TRUE["K"], TRUE["c"], TRUE["T"], 2.6)
    trace = sim(p, inputs, discretisation=disc, initial=13.0)  # starts far from steady state
    ss = periodic_steady_state(p, jax.tree.map(lambda x: x[:4], inputs), discretisation=disc)
    assert abs(float(trace.afr_sensor[4] - ss.afr_sensor[0])) > 0.1
    np.testing.assert_allclose(trace.afr_sensor[-4:], ss.afr_sensor, rtol=0, atol=1e-10)
    np.testing.assert_allclose(trace.afr_mix[-4:], ss.afr_mix, rtol=0, atol=1e-10)
    np.testing.assert_allclose(trace.afr_cylinder[-4:], ss.afr_cylinder, rtol=1e-13)
    # the default initial condition starts in that steady state
    periodic = sim(p, inputs, discretisation=disc)
    np.testing.assert_allclose(periodic.afr_sensor, trace.afr_sensor[-4:][np.arange(n) % 4], atol=1e-10)


def test_event_period_keeps_its_inputs_kind_and_float64_on_the_host():
    speeds = np.array([1000.0, 1600.0, 4321.0])
    with jax.enable_x64(False):  # host arithmetic must not drop to float32 with x64 off
        host = airflow.event_period_s(speeds, 4)
        scalar = airflow.event_period_s(1600.0, 6)
        traced = jax.jit(lambda s: airflow.event_period_s(s, 4))(jnp.asarray(speeds))
    assert isinstance(host, np.ndarray) and host.dtype == np.float64
    assert isinstance(scalar, np.floating) and scalar == 120.0 / (1600.0 * 6)
    assert isinstance(traced, jax.Array) and traced.dtype == jnp.float32
    for s, ts in zip(speeds, host):  # the definition, one event of a four-stroke cycle
        assert ts == 120.0 / (s * 4)
    np.testing.assert_allclose(np.asarray(traced), host, rtol=1e-6)


def test_tustin_dc_gain_is_one_and_paper_sign_would_be_zero():
    Ts = float(airflow.event_period_s(1600.0))
    for T in (0.005, 0.05, 0.3):
        assert complex(sensor.lag_response(T, Ts, 1.0 + 0j, "tustin")) == pytest.approx(1.0, abs=1e-12)
        assert complex(sensor.lag_response(T, Ts, 1.0 + 0j, "zoh")) == pytest.approx(1.0, abs=1e-12)
        # eq. 12 as printed, y(k) = a y(k-1) + b [u(k) - u(k-1)], as a plain loop on a unit
        # step: it responds, then decays to 0; with the sign corrected it settles at 1
        a, b, _ = (float(x) for x in sensor.lag_coefficients(T, Ts, "tustin"))
        printed, corrected, u_prev, peak = 0.0, 0.0, 0.0, 0.0
        for _ in range(int(60 * T / Ts) + 200):
            printed = a * printed + b * (1.0 - u_prev)
            corrected = a * corrected + b * (1.0 + u_prev)
            u_prev, peak = 1.0, max(peak, printed)
        assert peak > 0.01 and abs(printed) < 1e-9
        assert corrected == pytest.approx(1.0, abs=1e-9)
    # Tustin's numerator 1 + z^-1 vanishes at z = -1 (the alternating pattern)
    assert abs(complex(sensor.lag_response(0.05, Ts, -1.0 + 0j, "tustin"))) < 1e-12
    assert abs(complex(sensor.lag_response(0.05, Ts, -1.0 + 0j, "zoh"))) > 0.1
    # constant input -> constant output at that level
    n = 64
    inputs = EventInputs(jnp.asarray(np.tile(FO, n // 4), jnp.int32), jnp.full(n, 220.0),
                         jnp.full(n, 24.0), jnp.full(n, 1600.0))
    p = make_params([0.0] * 4, TRUE["c"], 0.05, 1.5)
    y = sim(p, inputs, discretisation="tustin", initial=10.0).afr_sensor
    L = float(airflow.air_charge_mg(220.0, 0.0, COEFFS, 1600.0)) / 24.0
    assert float(y[-1]) == pytest.approx(L, rel=1e-6)


def test_jit_equals_eager():
    _, inputs = make_inputs(4)
    p = make_params(TRUE["K"], TRUE["c"], TRUE["T"], 1.4)
    eager = simulate(p, inputs, discretisation="zoh")
    jitted = sim(p, inputs, discretisation="zoh")
    for a, b in zip(eager, jitted):
        np.testing.assert_allclose(a, b, rtol=1e-13)


def _param_batch(n, seed=0):
    rng = np.random.default_rng(seed)
    c = rng.dirichlet(np.ones(4), n)
    return make_params(rng.uniform(-0.05, 0.05, (n, 4)), c, rng.uniform(0.01, 0.2, n),
                       rng.uniform(0.0, 5.0, n), np.tile(COEFFS, (n, 1)), np.full(n, 1600.0))


def test_vmap_over_64_parameter_sets_equals_loop():
    _, inputs = make_inputs(5)
    batch = _param_batch(64)
    vsim = jax.jit(jax.vmap(partial(simulate, discretisation="zoh"), in_axes=(0, None)))
    ys = vsim(batch, inputs).afr_sensor
    for i in range(64):
        p = jax.tree.map(lambda x: x[i], batch)
        np.testing.assert_allclose(ys[i], sim(p, inputs, discretisation="zoh").afr_sensor, rtol=1e-12)


def test_vmap_over_logs_equals_loop():
    logs = [make_inputs(10 + i)[1] for i in range(8)]
    stacked = jax.tree.map(lambda *x: jnp.stack(x), *logs)
    p = make_params(TRUE["K"], TRUE["c"], TRUE["T"], 2.0)
    vsim = jax.jit(jax.vmap(partial(simulate, discretisation="zoh"), in_axes=(None, 0)))
    ys = vsim(p, stacked).afr_sensor
    for i, inp in enumerate(logs):
        np.testing.assert_allclose(ys[i], sim(p, inp, discretisation="zoh").afr_sensor, rtol=1e-12)


@pytest.mark.parametrize("disc", ["zoh", "tustin"])
def test_grad_matches_finite_differences(disc):
    _, inputs = make_inputs(6)
    w = jnp.asarray(np.random.default_rng(7).normal(size=N_EVENTS))

    def loss(K, c, T, d):
        p = make_params(K, c, T, d)
        return jnp.sum(w * sim(p, inputs, discretisation=disc).afr_sensor)

    args = (jnp.asarray(TRUE["K"]), jnp.asarray(TRUE["c"]), jnp.asarray(0.05), jnp.asarray(2.37))
    grads = jax.grad(loss, argnums=(0, 1, 2, 3))(*args)
    h = 1e-6
    for i, (a, g) in enumerate(zip(args, grads)):
        flat = np.asarray(a, float).reshape(-1)
        for j in range(flat.size):
            e = np.zeros_like(flat)
            e[j] = h
            up = [x if k != i else jnp.asarray((flat + e).reshape(np.shape(a))) for k, x in enumerate(args)]
            dn = [x if k != i else jnp.asarray((flat - e).reshape(np.shape(a))) for k, x in enumerate(args)]
            fd = (float(loss(*up)) - float(loss(*dn))) / (2 * h)
            assert float(np.asarray(g).reshape(-1)[j]) == pytest.approx(fd, rel=1e-5, abs=1e-6)


@pytest.mark.parametrize("disc", ["zoh", "tustin"])
def test_transfer_function_consistent_with_simulation_at_harmonics(disc):
    """Steady per-cylinder inputs make the cylinder A/F periodic in the firing order; once the
    simulation (started from a constant history) has settled, the DFT of the sensor over one
    cycle equals ``H(z_m)`` times the DFT of the cylinder A/F at the harmonics
    ``z_m = exp(2 pi i m / n_cyl)`` -- the DC value ``H(1) = sum(c) = 1`` and the three others."""
    p = make_params(TRUE["K"], TRUE["c"], 0.07, 3.3)
    n_cycles = 60
    cyl = np.tile(FO, n_cycles)
    ivo = np.array([212.0, 231.0, 219.0, 225.0])[cyl]
    inputs = EventInputs(jnp.asarray(cyl, jnp.int32), jnp.asarray(ivo), jnp.full(cyl.shape, 24.0),
                         jnp.full(cyl.shape, 1600.0))
    trace = sim(p, inputs, discretisation=disc, initial=14.7)
    x = np.fft.fft(np.asarray(trace.afr_cylinder)[-4:])
    y = np.fft.fft(np.asarray(trace.afr_sensor)[-4:])
    Ts = airflow.event_period_s(1600.0)
    z = np.exp(2j * np.pi * np.arange(4) / 4)
    H = np.array([complex(transfer_function(p, zm, Ts, disc)) for zm in z])
    assert H[0] == pytest.approx(1.0, abs=1e-12)
    assert np.max(np.abs(x[1:])) > 0.1  # the cylinders differ: the harmonics are excited
    np.testing.assert_allclose(y, H * x, atol=1e-9)


def test_stick_breaking_is_a_bijection_onto_the_simplex():
    rng = np.random.default_rng(8)
    for _ in range(20):
        s = rng.uniform(0, 1, 3)
        c = mixing.taps_from_stick(s)
        assert float(c.sum()) == pytest.approx(1.0, abs=1e-14)
        assert np.all(np.asarray(c) >= 0)
        np.testing.assert_allclose(mixing.stick_from_taps(c), s, rtol=1e-12)
    c = np.array([0.516, 0.278, 0.132, 0.074])
    np.testing.assert_allclose(mixing.taps_from_stick(mixing.stick_from_taps(c)), c, rtol=1e-12)


def test_mix_matches_convolution():
    c = np.array([0.5, 0.3, 0.2])
    x = np.random.default_rng(9).normal(size=20)
    np.testing.assert_allclose(mixing.mix(jnp.asarray(c), jnp.asarray(x)), np.convolve(x, c, "valid"),
                               rtol=1e-12)


@pytest.mark.parametrize("disc", ["zoh", "tustin"])
def test_closed_form_in_real_arithmetic_equals_the_dft_at_the_harmonics(disc):
    """The circular convolutions of periodic_steady_state against the definition
    ``Y_m = H(z_m) V_m`` (numpy FFT, transfer_function at the 4 harmonics), for delays
    beyond a cycle, fractional delays, more and fewer taps than cylinders, and 5 sets with
    their own speeds along a trailing axis."""
    rng = np.random.default_rng(11)
    z = np.exp(2j * np.pi * np.arange(4) / 4)
    for c, d, T in (([0.516, 0.278, 0.132, 0.074], 2.37, 0.05), ([0.4, 0.25, 0.15, 0.1, 0.06, 0.04], 5.8, 0.02),
                    ([0.7, 0.3], 9.0, 0.3), ([1.0], 0.0, 0.004)):
        p = make_params(TRUE["K"], np.asarray(c) / np.sum(c), T, d)
        ivo, fuel = rng.uniform(205, 235, (4, 5)), rng.uniform(22, 26, (4, 5))
        speed = np.repeat(rng.uniform(1200, 2400, (1, 5)), 4, axis=0)
        ci = EventInputs(jnp.asarray(np.repeat(FO[:, None], 5, axis=1)), jnp.asarray(ivo),
                         jnp.asarray(fuel), jnp.asarray(speed))
        ss = jax.jit(periodic_steady_state, static_argnames="discretisation")(p, ci, discretisation=disc)
        for s in range(5):
            afr = np.asarray(ss.afr_cylinder)[:, s]
            H = np.asarray(transfer_function(p, z, airflow.event_period_s(speed[0, s]), disc))
            M = np.asarray(mixing.taps_response(p.c, z))
            np.testing.assert_allclose(np.asarray(ss.afr_sensor)[:, s],
                                       np.real(np.fft.ifft(np.fft.fft(afr) * H)), rtol=0, atol=1e-11)
            np.testing.assert_allclose(np.asarray(ss.afr_mix)[:, s],
                                       np.real(np.fft.ifft(np.fft.fft(afr) * M)), rtol=0, atol=1e-11)


def test_sensor_kernel_per_event_delay_and_period_match_a_plain_loop():
    """The one sensor kernel takes settings per event (a delay and a period each event):
    delayed_lag equals the recursion written out event by event."""
    from afrjax.plant.sensor import delayed_lag, sensor_kernel

    rng = np.random.default_rng(0)
    n, pad = 40, 14
    u = rng.normal(size=(n + pad, 3))
    delay = rng.uniform(0.0, 3.0, size=n)
    period = rng.uniform(0.015, 0.025, size=n)
    for disc in ("zoh", "tustin"):
        kernel = sensor_kernel(0.05, delay[:, None], period[:, None], discretisation=disc, max_delay_events=12)
        y = np.asarray(delayed_lag(kernel, jnp.asarray(u), pad, jnp.zeros(3)))
        ref, y_prev = np.zeros((n, 3)), np.zeros(3)
        for k in range(n):
            Ts = period[k]
            pole, b0, b1 = ((2 * 0.05 - Ts) / (2 * 0.05 + Ts), Ts / (2 * 0.05 + Ts), Ts / (2 * 0.05 + Ts)) \
                if disc == "tustin" else (np.exp(-Ts / 0.05), 0.0, 1.0 - np.exp(-Ts / 0.05))
            i = int(np.floor(delay[k]))
            f = delay[k] - i
            at = lambda m: u[pad + k - m]
            y_prev = pole * y_prev + b0 * ((1 - f) * at(i) + f * at(i + 1)) + b1 * ((1 - f) * at(i + 1) + f * at(i + 2))
            ref[k] = y_prev
        np.testing.assert_allclose(y, ref, rtol=0, atol=1e-12)


def test_firing_order_maps_cylinders_and_phases_both_ways():
    from afrjax.plant.firing_order import FiringOrder

    fo = FiringOrder([1, 3, 4, 2])
    x_cyl = np.array([10.0, 20.0, 30.0, 40.0])
    x_phase = x_cyl[fo.cylinder_of_phase]
    assert list(x_phase) == [10.0, 30.0, 40.0, 20.0]  # cylinders 1, 3, 4, 2
    np.testing.assert_array_equal(x_phase[fo.phase_of_cylinder], x_cyl)
    assert fo.starting_at(4).cylinders == (4, 2, 1, 3)
    assert list(fo.cylinder_at(np.arange(6), first_cylinder=3)) == [3, 4, 2, 1, 3, 4]
    assert hash(fo) == hash(FiringOrder((1, 3, 4, 2)))  # static under jit
