"""A plain-numpy reference of the crank-angle reference engine (``afrjax.plant.engine``).

Written independently of the JAX code, as explicit loops over crank-angle steps: the
exhaust pulses are scattered onto one global step grid, the junction and the sensor are
stepped one crank-angle step at a time, and the sensor's transport delay is
``np.interp`` on absolute times. Used by ``tests/test_engine.py`` (float64 agreement) and
as the peer in ``benchmarks/engine.py`` (imported as ``tests._engine_reference``). Noise-free: returns the sensor's clean reading.

Every array may carry leading batch axes ``B`` (scenarios); the loops run over steps and
vectorise over the batch.
"""
from __future__ import annotations

import numpy as np


def _blowdown_cdf(u):
    u = np.clip(u, 0.0, 1.0)
    return u * u * (6.0 - 8.0 * u + 3.0 * u * u)  # Beta(2, 3)


def _displacement_cdf(u):
    u = np.clip(u, 0.0, 1.0)
    return 0.5 * (1.0 - np.cos(np.pi * u))  # half sine (piston speed)


def pulse_cdf(phi_deg, bd_start, bd_end, disp_start, disp_end, bd_fraction):
    """Fraction of one cycle's exhaust mass that has passed by ``phi_deg`` after its BDC."""
    return (bd_fraction * _blowdown_cdf((phi_deg - bd_start) / (bd_end - bd_start))
            + (1.0 - bd_fraction) * _displacement_cdf((phi_deg - disp_start) / (disp_end - disp_start)))


def simulate_numpy(air_mg, fuel_mg, speed_rpm, *, firing_order, crank_step_deg, runner_delay_deg,
                   pulse, junction_time_constant_s, sensor_time_constant_s, sensor_delay_s,
                   sample_phase_deg, warmup_cycles, flow_reference_mg_per_s=1.0, flow_exponent=0.0):
    """Simulate the reference engine with explicit step loops (float64).

    The flow law: per simulated cycle ``w``, ``r = (Q_w / Q_ref)^flow_exponent`` with
    ``Q_w`` its exhaust mass times ``speed / 120``; the junction's time constant is
    ``junction_time_constant_s / r`` and the delay is read on the flow time
    ``v(t) = int r dt``: ``u(t) = L(v^-1(v(t) - sensor_delay_s))`` (plug flow).

    **Arguments:**
    - ``air_mg``, ``fuel_mg``: shape (B, n_cycles, n_cyl), trapped air and delivered fuel
      per cycle and exhaust phase (phase p is cylinder ``firing_order[p]``).
    - ``speed_rpm``: shape (B, n_cycles).
    - ``runner_delay_deg``: shape (n_cyl,), cylinder-number order.
    - ``pulse``: ``(bd_start, bd_end, disp_start, disp_end, bd_fraction)`` [deg CA after BDC].
    - the time constants and the delay [s]; ``sample_phase_deg`` [deg CA after BDC].

    **Returns:** ``(afr_sensor, afr_junction)``, each shape (B, n_events): the clean sensor
    reading and the junction A/F at each event's sample instant.
    """
    air = np.asarray(air_mg, float)
    fuel = np.asarray(fuel_mg, float)
    speed = np.asarray(speed_rpm, float)
    batch = air.shape[:-2]
    n_cyl = air.shape[-1]
    ev_deg = 720.0 / n_cyl
    S = int(round(ev_deg / crank_step_deg))
    N = S * n_cyl
    # Extended cycles: warm-up on the first cycle, and one cycle either side for pulses.
    def extend(x, axis, before, after):
        first = np.take(x, [0] * before, axis=axis)
        last = np.take(x, [x.shape[axis] - 1] * after, axis=axis)
        return np.concatenate([first, x, last], axis=axis)

    air_x = extend(air, -2, warmup_cycles + 1, 1)
    fuel_x = extend(fuel, -2, warmup_cycles + 1, 1)
    speed_x = extend(speed, -1, warmup_cycles, 0)
    n_win = speed_x.shape[-1]  # simulated windows (cycles); air_x has one more either side
    n_steps = n_win * N
    # Boundary b sits at crank angle phase + b * step after BDC of the first simulated event.
    theta = sample_phase_deg + crank_step_deg * np.arange(n_steps + 1)
    dt = crank_step_deg / (6.0 * np.repeat(speed_x, N, axis=-1))  # (B, n_steps)
    t = np.concatenate([np.zeros(batch + (1,)), np.cumsum(dt, axis=-1)], axis=-1)
    # Inflow per step: every event's pulse scattered onto the grid.
    m_tot = np.zeros(batch + (n_steps,))
    m_fuel = np.zeros(batch + (n_steps,))
    fo = list(firing_order)
    first_deg, last_deg = min(pulse[0], pulse[2]), max(pulse[1], pulse[3])
    for c in range(n_win + 2):  # extended cycle c is simulated window c - 1
        for p in range(n_cyl):
            pos = (c - 1) * 720.0 + p * ev_deg + runner_delay_deg[fo[p] - 1]
            # only the steps the pulse touches
            lo = max(int(np.floor((pos + first_deg - sample_phase_deg) / crank_step_deg)) - 1, 0)
            hi = min(int(np.ceil((pos + last_deg - sample_phase_deg) / crank_step_deg)) + 1, n_steps)
            if hi <= lo:
                continue
            frac = np.diff(pulse_cdf(theta[lo:hi + 1] - pos, *pulse))
            m_tot[..., lo:hi] += frac * (air_x[..., c, p] + fuel_x[..., c, p])[..., None]
            m_fuel[..., lo:hi] += frac * fuel_x[..., c, p][..., None]
    # The flow ratio of each simulated cycle (extended cycle w + 1), held over its steps.
    q = (air_x[..., 1:n_win + 1, :] + fuel_x[..., 1:n_win + 1, :]).sum(-1) * speed_x / 120.0
    r = np.repeat((q / flow_reference_mg_per_s) ** flow_exponent, N, axis=-1)  # (B, n_steps)
    # Junction: a well-stirred volume, outflow = mass / tau, inflow constant within a step.
    tau = junction_time_constant_s / r
    cycle_s = 120.0 / speed_x[..., 0]
    M = tau[..., 0] * (air_x[..., 1, :] + fuel_x[..., 1, :]).sum(-1) / cycle_s
    F = tau[..., 0] * fuel_x[..., 1, :].sum(-1) / cycle_s
    L = np.empty(batch + (n_steps + 1,))
    L[..., 0] = (M - F) / F
    for s in range(n_steps):
        a = np.exp(-dt[..., s] / tau[..., s])
        g = tau[..., s] * (1.0 - a) / dt[..., s]
        M = a * M + g * m_tot[..., s]
        F = a * F + g * m_fuel[..., s]
        L[..., s + 1] = (M - F) / F
    # Transport delay to the sensor (flow times, linear interpolation).
    v = np.concatenate([np.zeros(batch + (1,)), np.cumsum(dt * r, axis=-1)], axis=-1)
    u = np.empty_like(L)
    for idx in np.ndindex(*batch):
        u[idx] = np.interp(v[idx] - sensor_delay_s, v[idx], L[idx])
    # Sensor: first-order lag, exact for an input linear within each step.
    T = sensor_time_constant_s
    y = np.empty_like(L)
    y[..., 0] = L[..., 0]
    for s in range(n_steps):
        x = dt[..., s] / T
        alpha = np.exp(-x)
        b1 = 1.0 - (1.0 - alpha) / x
        b0 = (1.0 - alpha) - b1
        y[..., s + 1] = alpha * y[..., s] + b0 * u[..., s] + b1 * u[..., s + 1]
    first = warmup_cycles * N
    samples = first + S * np.arange((n_win - warmup_cycles) * n_cyl)
    return y[..., samples], L[..., samples]
