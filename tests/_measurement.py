"""Re-time an event log into a time-based measurement, as a bench logger would record it."""
from __future__ import annotations

import numpy as np

from afrjax.data.measurement import Channel, Measurement


def retime(log, *, lambda_hz=1000.0, speed_hz=100.0, crank_hz=2000.0, input_hz=100.0,
           stoich=14.7, exhaust_bdc_deg=180.0, t0=0.0123, lead_deg=450.0, sensor=None):
    """Channels of ``log`` at their own rates.

    The crank angle is 0..720 wrapping with the exhaust BDC of the log's first cylinder at
    ``exhaust_bdc_deg + 180 * phase``; the sensor (``sensor(t)`` if given, else the log's
    sensor interpolated linearly between events) as lambda at ``lambda_hz``; commanded inputs
    sampled at ``input_hz`` from values that change ``lead_deg + 360`` deg CA before their
    event (so they are in effect ``lead_deg`` before it).
    """
    fo = list(log.firing_order)
    n = log.n_events
    speed = float(log.speed_rpm[0])
    deg_per_s = 6.0 * speed
    phase0 = fo.index(int(log.cylinder[0]))
    t_ev = t0 + log.time_s - log.time_s[0] + 0.05  # events start 50 ms into the recording
    t_end = t_ev[-1] + 0.05
    theta_ev0 = exhaust_bdc_deg + 180.0 * phase0

    def crank(t):
        return np.mod(theta_ev0 + (t - t_ev[0]) * deg_per_s, 720.0)

    grid = lambda hz: np.arange(t0, t_end, 1.0 / hz)
    tl, ts, tc, ti = grid(lambda_hz), grid(speed_hz), grid(crank_hz), grid(input_hz)
    lam = (sensor(tl) if sensor is not None else np.interp(tl, t_ev, log.afr_sensor)) / stoich
    ch = {
        "lambda": Channel("lambda", tl, lam),
        "speed_rpm": Channel("speed_rpm", ts, np.full(ts.size, speed)),
        "crank": Channel("crank", tc, crank(tc)),
    }
    change = t_ev - (lead_deg + 360.0) / deg_per_s

    def held(values, mask):  # value of the latest event (of mask) whose change time has passed
        idx = np.nonzero(mask)[0]
        j = np.searchsorted(change[idx], ti, side="right") - 1
        return np.where(j >= 0, np.asarray(values)[idx][np.clip(j, 0, None)], np.nan)

    for c in range(1, len(fo) + 1):
        ch[f"ivo_duration_{c}"] = Channel(f"ivo_duration_{c}", ti, held(log.ivo_duration_deg, log.cylinder == c))
    fuel = held(log.fuel_mg, np.ones(n, bool))
    ch["fuel_mg"] = Channel("fuel_mg", ti, fuel)
    ok = ~np.isnan(fuel)
    for name in list(ch):
        c = ch[name]
        keep = ~np.isnan(c.samples)
        ch[name] = Channel(name, c.time_s[keep], c.samples[keep])
    return Measurement(ch, "<retimed>"), t_ev


def write_mdf(meas: Measurement, path, version="4.10"):
    from asammdf import MDF, Signal

    mdf = MDF(version=version)
    for c in meas.channels.values():
        mdf.append([Signal(samples=c.samples, timestamps=c.time_s, name=c.name, unit=c.unit)])
    mdf.save(str(path), overwrite=True)
    mdf.close()
    return path


def write_timed_csv(meas: Measurement, path):
    times = np.unique(np.concatenate([c.time_s for c in meas.channels.values()]))
    cols = list(meas.channels)
    rows = ["time_s," + ",".join(cols)]
    lookup = {name: dict(zip(c.time_s.tolist(), c.samples.tolist())) for name, c in meas.channels.items()}
    for t in times.tolist():
        rows.append(repr(t) + "," + ",".join(repr(lookup[n][t]) if t in lookup[n] else "" for n in cols))
    path.write_text("\n".join(rows) + "\n")
    return path


def engine_sensor_trace(cfg):
    """The reference engine's event log for ``cfg`` and its sensor at every crank-angle step.

    Re-derives the continuous sensor signal from the engine's per-step junction trace
    (``afr_at_sensor``, linear between step boundaries) by the exact first-order-hold lag,
    independently of the engine's own per-event composition. **Returns:**
    ``(log, t_fine, y_fine)`` with the fine trace from the second logged cycle on.
    """
    import jax

    from afrjax.workflows.scenarios import make_scenario, simulate_log
    from afrjax.plant.engine import scenario_cycles
    from afrjax.workflows.models import engine_grid_from_config, engine_params_from_config
    from afrjax.plant.engine_model import make_cycle_inputs, simulate_engine

    log = simulate_log(cfg)
    key_scenario, key_plant = jax.random.split(jax.random.PRNGKey(cfg.seed))
    sc = make_scenario(cfg, key_scenario)
    fo, ivo, fuel, speed = scenario_cycles(cfg.engine.firing_order, sc.cylinder, sc.ivo_duration_deg,
                                           sc.fuel_mg, sc.speed_rpm)
    params = engine_params_from_config(cfg)
    key_scatter, key_noise = jax.random.split(key_plant)
    inputs = make_cycle_inputs(params, ivo, fuel, speed, key=key_scatter, firing_order=fo)
    tr = simulate_engine(params, inputs, key=key_noise, grid=engine_grid_from_config(cfg), record_steps=True)
    u = np.asarray(tr.steps.afr_at_sensor)  # (n_cycles, N), at step boundaries 1..N
    dt = np.asarray(tr.steps.dt_s)
    T = float(cfg.reference.sensor_time_constant_s or cfg.sensor.time_constant_s)
    n_cycles, N = u.shape
    y = float(np.asarray(tr.afr_sensor_clean)[len(fo)])  # sample at the start of cycle 1
    ts, ys = [float(np.asarray(tr.time_s)[len(fo)])], [y]
    for c in range(1, n_cycles):
        h = dt[c]
        a = np.exp(-h / T)
        b = (T / h) * (1 - a)
        u_prev = u[c - 1, -1]
        for n in range(N):
            y = a * y + u_prev * (b - a) + u[c, n] * (1 - b)
            u_prev = u[c, n]
            ts.append(ts[-1] + h)
            ys.append(y)
    return log, np.asarray(ts), np.asarray(ys)
