"""Mixing by mass: the junction's A/F is ``sum c_j air_j / sum c_j fuel_j`` (issue 17's charge
path, issue 16's item 3), against plain numpy loops, closed forms and the A/F model it reduces to."""
import json
import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from afrjax.config import load_config
from afrjax.errors import AfrjaxError, AfrjaxWarning
from afrjax.identify.datasets import steady_data
from afrjax.identify.objective import ObjectiveSpec, data_spec, fitness
from afrjax.identify.pipeline import problem
from afrjax.identify.space import SpaceLayout
from afrjax.observer import estimate_log, estimation_errors
from afrjax.observer.estimate import mass_mixture_taps
from afrjax.observer.models import event_mixture_taps, event_observer_models, make_observer_model
from afrjax.paramsfile import params_from_dict, params_to_dict
from afrjax.plant.airflow import event_period_s
from afrjax.plant.event_model import EventInputs, make_params, periodic_steady_state, simulate
from afrjax.workflows.identify import identify_logs
from afrjax.workflows.models import observer_settings_from_config
from afrjax.workflows.scenarios import charge_path_K, simulate_log

FO = (1, 3, 4, 2)
C = np.array([0.5, 0.28, 0.15, 0.07])
K = np.array([0.02, -0.03, 0.04, -0.01])


def _inputs(fuel_by_cyl, n_cycles=60, step_at=None, speed=1800.0, seed=0):
    """Random valve durations per set of 10 cycles, fuel per cylinder (changed for cylinder
    3 from ``step_at`` on)."""
    rng = np.random.default_rng(seed)
    n = 4 * n_cycles
    cyl = np.array([FO[k % 4] - 1 for k in range(n)])
    d = np.repeat(rng.uniform(205, 235, (n_cycles // 10, 4)), 10, axis=0).reshape(-1)
    fuel = np.asarray(fuel_by_cyl, float)[cyl]
    if step_at is not None:
        fuel[step_at:] *= np.where(cyl[step_at:] == 2, 1.1, 1.0)
    return EventInputs(jnp.asarray(cyl, jnp.int32), jnp.asarray(d), jnp.asarray(fuel), jnp.full(n, speed)), cyl, fuel


def _numpy_mixture(afr, fuel, c, n_cyl=4):
    """``sum c_j a_(k-j) / sum c_j f_(k-j)`` by a plain loop, the first cycle repeated before event 0."""
    n = len(afr)
    out = np.empty(n)
    for k in range(n):
        num = den = 0.0
        for j, cj in enumerate(c):
            i = k - j
            while i < 0:
                i += n_cyl
            num += cj * afr[i] * fuel[i]
            den += cj * fuel[i]
        out[k] = num / den
    return out


@pytest.mark.parametrize("disc", ["zoh", "tustin"])
def test_simulate_by_mass_is_the_mass_balance_and_the_af_model_where_the_fuel_is_equal(disc):
    p = make_params(K, C, 0.05, 2.4)
    inputs, cyl, fuel = _inputs([24.0, 21.5, 26.0, 23.0], step_at=120)
    mass = simulate(p, inputs, mixing="mass", discretisation=disc)
    afr = simulate(p, inputs, mixing="afr", discretisation=disc)
    np.testing.assert_array_equal(mass.afr_cylinder, afr.afr_cylinder)
    np.testing.assert_allclose(mass.afr_mix, _numpy_mixture(np.asarray(mass.afr_cylinder), fuel, C), rtol=1e-13)
    # the sensor is the same linear filter of its mixture: the A/F model with each event's fuel-weighted taps
    w = np.array([[C[j] * fuel[max(k - j, 0) if k - j >= 0 else (k - j) % 4] for j in range(4)] for k in range(len(fuel))])
    w /= w.sum(axis=1, keepdims=True)
    per_event = simulate(p._replace(c=jnp.asarray(w)), inputs, mixing="afr", discretisation=disc)
    # (once the start has decayed: before event 0 that run mixes the first cycle by event 0's taps)
    np.testing.assert_allclose(mass.afr_sensor[100:], per_event.afr_sensor[100:], rtol=1e-12)
    # the two differ to first order in the fuel spread...
    assert np.max(np.abs(mass.afr_mix - afr.afr_mix)) > 0.05
    # ... and are one model where every pulse carries the same fuel
    inputs_eq, _, _ = _inputs([23.0] * 4)
    np.testing.assert_allclose(simulate(p, inputs_eq, mixing="mass", discretisation=disc).afr_sensor,
                               simulate(p, inputs_eq, mixing="afr", discretisation=disc).afr_sensor, rtol=1e-13)


def test_periodic_steady_state_by_mass_is_the_long_run_of_the_simulation_and_the_harmonic_mean():
    p = make_params(K, C, 0.05, 1.7)
    fuel_by_cyl = np.array([24.0, 21.5, 26.0, 23.0])
    inputs, cyl, fuel = _inputs(fuel_by_cyl, n_cycles=80)
    d = np.full(len(cyl), 220.0)  # one valve duration: every cylinder's air differs by K only
    inputs = inputs._replace(ivo_duration_deg=jnp.asarray(d))
    tr = simulate(p, inputs, mixing="mass", initial=14.0)  # from a constant: the periodic state is reached
    ci = EventInputs(*(x[-4:] for x in inputs[:4]))
    ss = periodic_steady_state(p, ci, mixing="mass")
    np.testing.assert_allclose(ss.afr_sensor, tr.afr_sensor[-4:], rtol=1e-10)
    np.testing.assert_allclose(ss.afr_mix, tr.afr_mix[-4:], rtol=1e-12)
    # equal taps and equal air: the mixture is the harmonic mean of the cylinders' A/F (without
    # K), where mixing by A/F gives the arithmetic mean
    q = make_params(np.zeros(4), np.full(4, 0.25), 0.05, 0.0)
    lam = np.asarray(periodic_steady_state(q, ci, mixing="mass").afr_cylinder)
    np.testing.assert_allclose(periodic_steady_state(q, ci, mixing="mass").afr_mix, 4.0 / np.sum(1.0 / lam), rtol=1e-13)
    np.testing.assert_allclose(periodic_steady_state(q, ci, mixing="afr").afr_mix, np.mean(lam), rtol=1e-13)


def test_event_mixture_taps_and_the_per_event_observer_model_reproduce_the_plant():
    inputs, cyl, fuel = _inputs([24.0, 21.5, 26.0, 23.0], step_at=120)
    inputs = inputs._replace(ivo_duration_deg=jnp.full(len(cyl), 220.0))  # the A/F steps only at event 120
    n_back = 8
    W = event_mixture_taps(C, fuel, 4, n_back)
    # against a loop: [k, m] the weights of the mixture at k - m on the pulses before it
    for k in (0, 3, 50, 121, 130):
        for m in (0, 2, 5):
            e = k - m
            f = [fuel[(e - j) % 4] if e - j < 0 else fuel[e - j] for j in range(4)]
            w = C * f / np.sum(C * f)
            np.testing.assert_allclose(W[k, m], w, rtol=1e-14)
    np.testing.assert_array_equal(event_mixture_taps(C, fuel, 4, n_back, mixing="afr"), np.broadcast_to(C, W.shape))
    ts = float(event_period_s(1800.0, 4))
    for disc in ("zoh", "tustin"):
        for delay in (0.0, 1.4, 3.0):
            p = make_params(K, C, 0.05, delay)
            tr = simulate(p, inputs, mixing="mass", discretisation=disc)
            lam, y = np.asarray(tr.afr_cylinder), np.asarray(tr.afr_sensor)
            n = len(lam)
            m = event_observer_models(jnp.asarray(W), jnp.full(n, 0.05), jnp.full(n, delay), jnp.full(n, ts), 4,
                                      discretisation=disc)
            F = np.asarray(m.F)
            # the one-step prediction of the sensor from the true state is exact wherever the
            # cyclic state holds (not in the cycle where cylinder 3's fuel steps)
            for k in list(range(12, 110)) + list(range(140, n)):
                z = np.r_[lam[k - 1::-1][:4], y[k - 1]]
                assert abs((F[k] @ z)[4] - y[k]) < 1e-12, (disc, delay, k)
            # with the fuel equal, the event model is the time-invariant one
            eq = event_observer_models(jnp.asarray(np.broadcast_to(C, W.shape)), jnp.full(n, 0.05), jnp.full(n, delay),
                                       jnp.full(n, ts), 4, discretisation=disc)
            ti = make_observer_model(p, ts, FO, discretisation=disc)
            np.testing.assert_allclose(eq.F[5], ti.F[0], atol=1e-15)
    paper = event_observer_models(jnp.asarray(W), jnp.full(len(fuel), 0.05), jnp.zeros(len(fuel)),
                                  jnp.full(len(fuel), ts), 4, kind="paper")
    np.testing.assert_allclose(paper.H[50], W[50, 0], rtol=1e-14)  # 4 taps on 4 cyclic states


SMALL = ["plant=event", "engine.air_path=charge", "scenarios.identification.n_sets=16",
         "scenarios.identification.set_cycles=20", "identify.generations=60", "identify.population_size=32",
         "identify.n_seeds=2", "identify.polish_steps=20", "identify.progress=false", "identify.rls=false"]


def test_identification_by_mass_fits_a_mass_plant_at_the_noise_floor_and_the_af_model_does_not():
    over = [*SMALL, "mixing.by=mass"]
    cfg = load_config(over)
    logs = [simulate_log(load_config([*over, f"seed={s}"])) for s in (0, 1)]
    data = steady_data(logs[0])[0]
    spec = ObjectiveSpec("steady", "zoh", 12, "mass")
    assert data_spec(spec, [data]).mixing == "mass"  # the charge path's fuel trims differ by cylinder
    layout = SpaceLayout(4, 4, False)
    assert problem(layout, spec).prepare is None and problem(layout, ObjectiveSpec()).prepare is not None
    truth = charge_path_K(cfg)
    for mixing in ("mass", "afr"):
        res = identify_logs(logs, load_config([*SMALL, f"mixing.by={mixing}"]), sources=["a", "b"])
        for r in res:
            assert r.mixing == mixing
            se = np.asarray(r.extra["std_errors"]["K"], float)
            fit = float(r.extra["fitness"])
            if mixing == "mass":  # the plant's own model: K within 3 se, the fit at the noise floor (2.0)
                np.testing.assert_array_less(np.abs(np.asarray(r.K) - truth), 3 * se)
                assert fit < 2.2, fit
            else:
                assert fit > 2.3, fit
    # where the fuel is equal within every set the spec becomes "afr" (the normal form serves it)
    emvt = simulate_log(load_config(["plant=event", "scenarios.identification.n_sets=6",
                                     "scenarios.identification.set_cycles=8"]))
    assert data_spec(spec, [steady_data(emvt)[0]]).mixing == "afr"
    p = make_params(K, C, 0.05, 2.0)
    d = steady_data(emvt)[0]
    assert float(fitness(p, d, spec)) == pytest.approx(float(fitness(p, d, ObjectiveSpec())), rel=1e-12)


def _charge_steps(extra=()):
    over = ["plant=event", "engine.air_path=charge", "scenario=ivct-steps", "scenarios.ivct_steps.step_cycles=40",
            "sensor.noise_std=0", *extra]
    return load_config(over), simulate_log(load_config(over))


def _true_params(cfg, mixing):
    from afrjax.config import sensor_delay_s

    return params_from_dict({"c": list(cfg.mixing.c), "K": [float(v) for v in charge_path_K(cfg)],
                             "time_constant_s": float(cfg.sensor.time_constant_s), "delay_s": sensor_delay_s(cfg),
                             "discretisation": "zoh", "air_path": "charge", "mixing": mixing})


def test_the_augmented_observer_by_mass_follows_a_mass_plant_and_by_af_it_does_not():
    cfg, log = _charge_steps()
    ocfg = observer_settings_from_config(load_config(["observer.model=augmented"]))
    errs = {}
    for mixing in ("mass", "afr"):
        est = estimate_log(log, _true_params(cfg, mixing), ocfg, warn=False)
        errs[mixing] = estimation_errors(est.afr_est, est.afr_cylinder_est, log).steady_max
    # noise-free, the true parameters: by mass only the filter's convergence is left (0.13 % on
    # the EMVT plant's equal-fuel steps of this length), by A/F a bias of about 2 %
    assert errs["mass"] < 2e-3 and errs["afr"] > 10 * errs["mass"], errs
    # the periodic model takes the same per-event taps
    est = estimate_log(log, _true_params(cfg, "mass"), ocfg._replace(model="periodic"), warn=False)
    assert estimation_errors(est.afr_est, est.afr_cylinder_est, log).steady_max < 2e-3
    # the known-input observer (the model predicts each charge) is exact by mass, off by A/F
    known = {}
    for mixing in ("mass", "afr"):
        est = estimate_log(log, _true_params(cfg, mixing), ocfg._replace(model="known-input"), warn=False)
        known[mixing] = estimation_errors(est.afr_est, est.afr_cylinder_est, log).steady_max
    assert known["mass"] < 1e-5 and known["afr"] > 2e-3, known
    # where the cylinders' fuel is equal, mixing by mass changes nothing, to the bit
    cfg_e = load_config(["plant=event", "scenario=ivct-steps", "scenarios.ivct_steps.step_cycles=12"])
    emvt = simulate_log(cfg_e)
    p_mass, p_afr = (params_from_dict({**params_to_dict(_true_params(cfg_e, m)), "air_path": "emvt"})
                     for m in ("mass", "afr"))
    assert mass_mixture_taps(emvt, p_mass, 2.0, "augmented").taps is None
    a = estimate_log(emvt, p_mass, ocfg, warn=False)
    b = estimate_log(emvt, p_afr, ocfg, warn=False)
    np.testing.assert_array_equal(a.afr_est, b.afr_est)


def test_the_fixed_gain_observer_mixing_by_af_warns_on_a_log_whose_fuel_differs():
    cfg, log = _charge_steps()
    p = _true_params(cfg, "mass")
    base = observer_settings_from_config(load_config([]))
    for ocfg, who in ((base._replace(model="augmented", steady_state=True), "steady_state=true"),):
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            try:
                estimate_log(log, p, ocfg)
            except AfrjaxError:
                pass
        msgs = [str(w.message) for w in caught if issubclass(w.category, AfrjaxWarning) and "mixes by" in str(w.message)]
        assert len(msgs) == 1 and who in msgs[0] and "\n" not in msgs[0], (who, msgs)
    for model in ("augmented", "known-input"):  # these mix by mass
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            estimate_log(log, p, base._replace(model=model))
        assert not [w for w in caught if "mixes by" in str(w.message)]


def test_params_files_carry_the_mixing_and_old_files_read_as_af():
    d = {"c": [0.5, 0.3, 0.2], "K": [0, 0, 0, 0], "time_constant_s": 0.05, "delay_s": 0.0375, "discretisation": "zoh"}
    assert params_from_dict(d).mixing == "afr"
    p = params_from_dict({**d, "mixing": "mass"})
    assert p.mixing == "mass" and json.loads(json.dumps(params_to_dict(p)))["mixing"] == "mass"
    with pytest.raises(AfrjaxError, match="'mixing' must be one of mass, afr"):
        params_from_dict({**d, "mixing": "volume"})


def test_a_one_point_map_mixes_by_mass_as_its_point_does():
    from afrjax.paramsmap import single_point_map

    cfg, log = _charge_steps(["scenarios.ivct_steps.step_cycles=16"])
    p = _true_params(cfg, "mass")
    m = single_point_map(p, speed_rpm=float(cfg.engine.speed_rpm), load=float(np.mean(log.air_mg)), load_key="air_mg")
    base = observer_settings_from_config(load_config([]))
    for model in ("augmented", "known-input"):
        ocfg = base._replace(model=model)
        a = estimate_log(log, p, ocfg, warn=False)
        b = estimate_log(log, m, ocfg, warn=False)
        np.testing.assert_allclose(b.afr_est, a.afr_est, rtol=0, atol=1e-10)
        # and neither is the A/F-mixing observer
        c = estimate_log(log, _true_params(cfg, "afr"), ocfg, warn=False)
        assert np.max(np.abs(c.afr_est - a.afr_est)) > 0.05
    # auto runs known-input on the charge path with parameters that mix by mass, augmented by A/F
    assert estimate_log(log, p, base, warn=False).observer == "known-input"
    assert estimate_log(log, m, base, warn=False).observer == "known-input"
    assert estimate_log(log, _true_params(cfg, "afr"), base, warn=False).observer == "augmented"


# --- the side K is on: injectors (fuel) or charge (air) -------------------------------------

K_FUEL = np.array([0.03, -0.02, 0.0, 0.04])


def _fuel_side_log(over, noise_std, seed=0):
    """An EMVT log (common logged fuel) whose sensor is the event model mixing by mass with K
    on the fuel: the delivered fuel is the logged one over 1 + K, as injectors deviate."""
    cfg = load_config(over)
    log = simulate_log(cfg)
    from afrjax.config import sensor_delay_s

    p = make_params(K_FUEL, list(cfg.mixing.c), float(cfg.sensor.time_constant_s),
                    sensor_delay_s(cfg) / float(event_period_s(float(cfg.engine.speed_rpm), 4)),
                    list(cfg.engine.airflow_coeffs), float(cfg.engine.airflow_speed_rpm))
    y = np.asarray(simulate(p, log.inputs(), mixing="mass", deviation="fuel").afr_sensor)
    rng = np.random.default_rng(seed)
    return log.with_sensor(y + noise_std * rng.standard_normal(y.shape)), cfg


def test_the_fuel_side_weighs_each_pulse_by_its_delivered_fuel():
    p = make_params(K_FUEL, C, 0.05, 1.3)
    inputs, cyl, fuel = _inputs([23.0] * 4)  # the commanded fuel is common
    tr = simulate(p, inputs, mixing="mass", deviation="fuel")
    delivered = fuel / (1.0 + K_FUEL[cyl])
    air = np.asarray(tr.afr_cylinder) * delivered  # the cylinder's A/F is (1 + K) air / fuel either way
    np.testing.assert_allclose(tr.afr_cylinder, simulate(p, inputs, mixing="mass").afr_cylinder, rtol=1e-15)
    np.testing.assert_allclose(tr.afr_mix, _numpy_mixture(air / delivered, delivered, C), rtol=1e-13)
    # with the fuel common, K on the air is the A/F model; on the fuel it is not
    np.testing.assert_allclose(simulate(p, inputs, mixing="mass").afr_mix, simulate(p, inputs).afr_mix, rtol=1e-13)
    assert np.max(np.abs(tr.afr_mix - simulate(p, inputs).afr_mix)) > 1e-3
    inputs = inputs._replace(ivo_duration_deg=jnp.full(len(cyl), 220.0))  # one steady state, reached
    ci = EventInputs(*(x[-4:] for x in inputs[:4]))
    long = simulate(p, inputs, mixing="mass", deviation="fuel", initial=14.0)
    np.testing.assert_allclose(periodic_steady_state(p, ci, mixing="mass", deviation="fuel").afr_sensor,
                               long.afr_sensor[-4:], rtol=1e-10)


def test_deviation_auto_finds_injector_deviations_and_keeps_the_air_side_without_evidence():
    from afrjax.workflows.identify import DEVIATION_CHI2, deviation_evidence

    over = ["plant=event", "scenarios.identification.n_sets=16", "scenarios.identification.set_cycles=20",
            "identify.generations=60", "identify.population_size=32", "identify.n_seeds=2", "identify.polish_steps=20",
            "identify.progress=false", "identify.rls=false"]
    log, cfg = _fuel_side_log(over, 0.02)
    auto, = identify_logs([log], cfg, sources=["fuel-side"])
    assert auto.deviation == "fuel" and auto.extra["deviation_fitness"]["evidence"] > DEVIATION_CHI2
    se = np.asarray(auto.extra["std_errors"]["K"], float)
    np.testing.assert_array_less(np.abs(np.asarray(auto.K) - K_FUEL), 4 * se)
    air, = identify_logs([log], load_config([*over, "mixing.deviation=air"]), sources=["air"])
    assert air.deviation == "air" and np.max(np.abs(np.asarray(air.K) - K_FUEL)) > 6 * np.max(se)
    # the charge deviations of the event plant (K on the air): auto keeps the air side
    plain = simulate_log(cfg)
    res, = identify_logs([plain], cfg, sources=["air-side"])
    assert res.deviation == "air" and res.extra["deviation_fitness"]["evidence"] < DEVIATION_CHI2
    # the evidence: n (f_air^2 - f_fuel^2) / min f^2, in closed form
    r = lambda f, n: type("R", (), {"fitness": f, "info": type("I", (), {"n_samples": n})})()
    assert deviation_evidence(r(3.0, 1000), r(2.0, 1000)) == pytest.approx(1000 * 5 / 4)
    assert deviation_evidence(r(2.0, 1000), r(3.0, 1000)) == pytest.approx(-1000 * 5 / 4)
    assert deviation_evidence(r(2.0, 1000), r(np.inf, 1000)) == -np.inf


def test_observers_with_K_on_the_fuel_follow_injector_deviations():
    log, cfg = _fuel_side_log(["plant=event", "scenario=ivct-steps", "scenarios.ivct_steps.step_cycles=40"], 0.0)
    from afrjax.config import sensor_delay_s

    base = {"c": list(cfg.mixing.c), "K": K_FUEL.tolist(), "time_constant_s": float(cfg.sensor.time_constant_s),
            "delay_s": sensor_delay_s(cfg), "discretisation": "zoh", "mixing": "mass"}
    truth = log.with_sensor(log.afr_sensor)
    # the true cylinder A/F: (1 + K) air / fuel, as the plant has it
    lam = np.asarray(simulate(make_params(K_FUEL, list(cfg.mixing.c), 0.05, 2.0, list(cfg.engine.airflow_coeffs),
                                          float(cfg.engine.airflow_speed_rpm)), log.inputs()).afr_cylinder)
    from dataclasses import replace as dreplace

    truth = dreplace(truth, afr_cylinder=lam)
    ocfg = observer_settings_from_config(load_config([]))
    for model in ("known-input", "augmented"):
        errs = {}
        for side in ("fuel", "air"):
            est = estimate_log(truth, params_from_dict({**base, "deviation": side}), ocfg._replace(model=model), warn=False)
            errs[side] = estimation_errors(est.afr_est, est.afr_cylinder_est, truth).steady_max
        assert errs["fuel"] < 2e-3 and errs["air"] > 1.5 * errs["fuel"], (model, errs)
    assert params_from_dict(base).deviation == "air"
    with pytest.raises(AfrjaxError, match="'deviation' must be one of air, fuel"):
        params_from_dict({**base, "deviation": "both"})


def test_fuel_is_common_by_row_against_a_loop_of_fuel_is_common():
    """Each row's used entries equal to rtol, as fuel_is_common of that row's used entries
    (rows with one value off by more or less than rtol, rows with nothing used, a zero row)."""
    from afrjax.plant.mixing import fuel_is_common, fuel_is_common_by_row

    rng = np.random.default_rng(5)
    fuel = np.full((12, 4), 23.96)
    fuel[1, 2] *= 1 + 1e-9             # off beyond rtol
    fuel[2, 3] *= 1 + 1e-14            # within rtol
    fuel[3] = rng.uniform(20, 30, 4)   # all different
    fuel[4] = 0.0                      # zero fuel, common
    fuel[5, 0] = 99.0                  # off, but not used below
    used = np.ones(fuel.shape, bool)
    used[5, 0] = False
    used[6] = False                    # nothing used
    used[7, :2] = False
    fuel[7, 0] = 1.0                   # an unused first entry
    got = fuel_is_common_by_row(fuel, used)
    ref = np.array([fuel_is_common(f[u]) for f, u in zip(fuel, used)])
    np.testing.assert_array_equal(got, ref)
    assert list(got[:8]) == [True, False, True, False, True, True, True, True]


def test_one_compiled_polish_fits_either_side_with_each_sides_own_residuals(monkeypatch):
    """The objective that reads K's side from the space (``SIDE_FROM_SPACE``) is the air
    side's at ``fuel_share`` 0 (mixing by A/F where the fuel is common, as ``data_spec``
    picks) and the fuel side's at 1, steady and transient; ``mixing_fuel_mg`` with the side
    as a number is the named sides' (numpy). And ``mixing.deviation=auto`` polishes both
    sides with one residual function, step count and batch shape: one compiled program,
    the fuel side's seed ``s`` from where the air side's seed ``s`` ended (not every seed
    from the best: the fuel side's seeds then spread as the air side's do)."""
    import importlib
    from dataclasses import replace

    from afrjax.identify.objective import SIDE_FROM_SPACE, unit_residuals
    from afrjax.identify.pipeline import prepare
    from afrjax.plant.event_model import mixing_fuel_mg
    from afrjax.workflows.identify import settings_from_config, space_from_config

    rng = np.random.default_rng(3)
    Kn, cyl, fuel = rng.normal(0, 0.03, 4), rng.integers(0, 4, 50), rng.uniform(20, 25, 50)
    np.testing.assert_array_equal(mixing_fuel_mg(Kn, cyl, fuel, np.float64(0.0)), mixing_fuel_mg(Kn, cyl, fuel, "air"))
    np.testing.assert_allclose(mixing_fuel_mg(Kn, cyl, fuel, np.float64(1.0)), fuel / (1 + Kn[cyl]), rtol=1e-15)

    over = ["plant=event", "scenarios.identification.n_sets=16", "scenarios.identification.set_cycles=20",
            "identify.generations=60", "identify.population_size=32", "identify.n_seeds=2", "identify.polish_steps=20",
            "identify.progress=false", "identify.rls=false"]
    log, cfg = _fuel_side_log(over, 0.02)
    for kind in ("steady", "simulate"):
        settings = settings_from_config(load_config([*over, f"identify.objective={kind}"]), log)
        layout, spec = settings.layout, replace(settings.spec, mixing="mass")
        space = space_from_config(cfg, layout, log)
        data, _ = prepare(log, replace(settings, spec=spec))
        either = replace(spec, deviation=SIDE_FROM_SPACE)
        for u in rng.uniform(0.1, 0.9, (3, layout.dim)):
            for share, side in ((0.0, "air"), (1.0, "fuel")):
                own = data_spec(replace(spec, deviation=side), [data])
                assert own.mixing == ("afr" if side == "air" else "mass")  # the logged fuel is common
                got = unit_residuals(u, space._replace(fuel_share=np.float64(share)), data, layout=layout, spec=either)
                want = unit_residuals(u, space, data, layout=layout, spec=own)
                np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-12 * np.max(np.abs(want)))
    calls = []
    search_module = importlib.import_module("afrjax.identify.search")
    polish_batch = search_module.polish_batch
    starts, ends = {0.0: [], 1.0: []}, {0.0: [], 1.0: []}

    def spy(fn, u, d, **kw):
        share = float(np.max(d[0].fuel_share))
        calls.append((fn, kw["steps"], np.shape(u), share, int(kw["max_steps"])))
        out = polish_batch(fn, u, d, **kw)
        starts[share].append(np.asarray(u))
        ends[share].append(np.asarray(out.u))
        return out

    monkeypatch.setattr(search_module, "polish_batch", spy)
    auto, = identify_logs([log], cfg, sources=["fuel-side"])
    assert auto.deviation == "fuel"
    assert len({c[:3] for c in calls}) == 1, calls  # one program
    # both sides polished with it, each with its own steps (the air side's identify.polish_steps)
    assert {c[3:] for c in calls} == {(0.0, 20), (1.0, 60)}, calls
    air_end = ends[0.0][-1]  # the air side's result: its last polish, one row per seed
    assert air_end.shape[0] == 2 and not np.array_equal(air_end[0], air_end[1])  # the seeds differ
    for u in starts[1.0]:  # the fit, then the same polish with its analysis
        np.testing.assert_array_equal(u, air_end)
