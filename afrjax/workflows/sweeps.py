"""Estimation error against sensor noise and sensor time constant, in one vmapped call.

For every pair ``(noise_std, time_constant_s)`` of ``experiment.noise_stds`` x
``experiment.time_constants_s`` the plant (``cfg.plant``) runs the ``ivct-steps`` scenario
with that sensor, and the augmented and the paper's observer, built with that sensor's true
time constant and delay and ``r = max(noise_std, 0.005)^2``, estimate every cylinder's A/F.
The observers' taps: on the event model its true ``mixing.c``; on the reference engine
(which has no true taps) the taps identified, for every grid point, from the 40
identification sets simulated with that sensor -- all grid points in one vmapped DE call.
Plants, identification and observers run for the whole grid in vmapped calls; the scores
(:func:`afrjax.observer.estimate.estimation_errors`) follow per grid point.
"""
from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
from omegaconf import DictConfig

from ..config import load_config, to_container
from ..data.eventlog import EventLog
from .scenarios import make_scenario, true_params
from ..observer import (cylinder_estimates, estimation_errors, initial_state, kalman_filter,
                        make_observer_model, phase_index)
from ..observer.estimate import input_steps
from ..plant.airflow import event_period_s
from ..plant.event_model import simulate


def _observer_means(params, y, cylinder, q_event, period_s, r, *, fo, kind, disc, q, init_samples, p0):
    model = make_observer_model(params, period_s, fo, kind=kind, discretisation=disc, q=q, r=r)
    init = initial_state(model, y, len(fo), n_samples=init_samples, p0=p0)
    res = kalman_filter(model, y, phase_index(model, cylinder), init, q_event=q_event, cov="none")
    return cylinder_estimates(res.mean, cylinder, fo)


def _axes_only(tree, *fields: str):
    """vmap in_axes for a NamedTuple batched along ``fields`` only."""
    return type(tree)(**{f: (0 if f in fields else None) for f in tree._fields})


def _identified_taps(cfg, T, N, engine_runs, key):
    """Taps identified (K and c, sensor known) for every grid point, in one DE call."""
    from ..identify import identify_data, prepare
    from .identify import settings_from_config, space_from_config

    cfg_id = load_config(base={**to_container(cfg), "scenario": "identification"})
    sc = make_scenario(cfg_id, jax.random.fold_in(key, 1))
    y, afr_cyl = engine_runs(sc, jax.random.fold_in(key, 2))
    fo = tuple(int(v) for v in cfg.engine.firing_order)
    logs = [EventLog(event=np.arange(len(sc.cylinder)), cylinder=sc.cylinder, speed_rpm=sc.speed_rpm,
                     ivo_duration_deg=sc.ivo_duration_deg, fuel_mg=sc.fuel_mg, afr_sensor=np.asarray(y[g]),
                     firing_order=fo, set=sc.set, afr_cylinder=np.asarray(afr_cyl[g])) for g in range(len(T))]
    settings = settings_from_config(cfg_id, logs[0])
    spaces = [space_from_config(cfg_id, settings.layout, log)._replace(
        time_constant_s=jnp.asarray(float(t), dtype=jnp.result_type(float))) for t, log in zip(T, logs)]
    datas = [prepare(log, settings)[0] for log in logs]
    res = identify_data(spaces, datas, settings, jax.random.fold_in(key, 3), progress=False)
    return jnp.asarray(np.stack([r.c for r in res]))


def noise_sweep(cfg: DictConfig, *, key: jax.Array, taps=None) -> dict:
    """Run the sweep. ``taps``: the observer's c (default: ``mixing.c`` for the event plant,
    the engine's effective taps for the reference engine).

    **Returns:** a dict with ``noise_stds``, ``time_constants_s`` and, per observer,
    ``steady_max`` and ``steady_max_vs_mean`` of shape (n_noise, n_time_constants).
    """
    cfg = load_config(base={**to_container(cfg), "scenario": "ivct-steps"})
    x = cfg.experiment
    noise = np.asarray(x.noise_stds, dtype=float)
    tcs = np.asarray(x.time_constants_s, dtype=float)
    N, T = np.meshgrid(noise, tcs, indexing="ij")
    N, T = N.reshape(-1), T.reshape(-1)
    G = N.size
    k_sc, k_plant = jax.random.split(key)
    sc = make_scenario(cfg, k_sc)
    inputs = sc.inputs()
    fo = tuple(int(c) for c in cfg.engine.firing_order)
    n_cyl = len(fo)
    dtype = jnp.result_type(float)
    base = true_params(cfg)
    if cfg.plant == "event":
        batch = base._replace(time_constant_s=jnp.asarray(T, dtype))
        axes = _axes_only(base, "time_constant_s")
        sim = jax.jit(jax.vmap(functools.partial(simulate, discretisation=cfg.sensor.discretisation,
                                                 max_delay_events=cfg.sensor.max_delay_events), in_axes=(axes, None)))
        trace = sim(batch, inputs)
        clean, afr_cyl = trace.afr_sensor, trace.afr_cylinder[0]
        y = clean + jnp.asarray(N, dtype)[:, None] * jax.random.normal(k_plant, clean.shape, jnp.float32).astype(dtype)
        c = jnp.broadcast_to(jnp.asarray(cfg.mixing.c if taps is None else taps, dtype),
                             (G, len(cfg.mixing.c if taps is None else taps)))
    else:
        from ..plant.engine import scenario_cycles, simulate_plant
        from ..workflows.models import engine_grid_from_config, engine_params_from_config

        ep = engine_params_from_config(cfg, dtype)
        ep = jax.tree.map(lambda a: jnp.broadcast_to(a, (G,) + jnp.shape(a)), ep)
        ep = ep._replace(sensor_time_constant_s=jnp.asarray(T, dtype), noise_std=jnp.asarray(N, dtype))
        grid = engine_grid_from_config(cfg)
        run = jax.jit(jax.vmap(functools.partial(simulate_plant, grid=grid), in_axes=(0, None, None, None, 0)))

        def engine_runs(scenario, key):
            _, ivo, fuel, speed = scenario_cycles(fo, scenario.cylinder, scenario.ivo_duration_deg,
                                                     scenario.fuel_mg, scenario.speed_rpm)
            tr = run(ep, jnp.asarray(ivo, dtype), jnp.asarray(fuel, dtype), jnp.asarray(speed, dtype),
                     jax.random.split(key, G))
            n = len(scenario.cylinder)
            return tr.afr_sensor[:, :n], tr.afr_cylinder[:, :n]

        y, afr_cyl_all = engine_runs(sc, k_plant)
        afr_cyl = None
        c = _identified_taps(cfg, T, N, engine_runs, key) if taps is None else \
            jnp.broadcast_to(jnp.asarray(taps, dtype), (G, len(taps)))
    cylinder = inputs.cylinder
    q_event = jnp.asarray(cfg.observer.q_step * input_steps(sc.ivo_duration_deg, sc.fuel_mg, n_cyl),
                          dtype)
    period = event_period_s(float(cfg.engine.speed_rpm), n_cyl)
    r = jnp.maximum(jnp.asarray(N, dtype), 0.005) ** 2
    out = {"noise_stds": noise.tolist(), "time_constants_s": tcs.tolist(), "plant": cfg.plant,
           "taps": np.asarray(c).reshape(len(noise), len(tcs), -1).tolist()}
    for kind in ("augmented", "paper"):
        params = base._replace(c=c, time_constant_s=jnp.asarray(T, dtype))
        axes = _axes_only(base, "c", "time_constant_s")
        fn = jax.jit(jax.vmap(functools.partial(
            _observer_means, fo=fo, kind=kind, disc=cfg.sensor.discretisation, q=cfg.observer.q,
            init_samples=cfg.observer.init_samples, p0=cfg.observer.p0),
            in_axes=(axes, 0, None, None, None, 0)))
        est, exh = fn(params, y, cylinder, q_event, period, r)
        est, exh = np.asarray(est), np.asarray(exh)
        steady, vs_mean = np.empty(G), np.empty(G)
        for g in range(G):
            true_cyl = np.asarray(afr_cyl if afr_cyl is not None else afr_cyl_all[g], dtype=float)
            log = EventLog(event=np.arange(len(sc.cylinder)), cylinder=sc.cylinder, speed_rpm=sc.speed_rpm,
                           ivo_duration_deg=sc.ivo_duration_deg, fuel_mg=sc.fuel_mg,
                           afr_sensor=np.asarray(y[g]), firing_order=fo, afr_cylinder=true_cyl)
            s = estimation_errors(est[g], exh[g], log, settle_tol=cfg.observer.settle_tol)
            steady[g], vs_mean[g] = s.steady_max, s.steady_max_vs_mean
        out[kind] = {"steady_max": steady.reshape(len(noise), len(tcs)).tolist(),
                     "steady_max_vs_mean": vs_mean.reshape(len(noise), len(tcs)).tolist()}
    return out
