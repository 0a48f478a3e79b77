"""Independent plain-numpy references (float64 loops) for the tests."""
from __future__ import annotations

import math

import numpy as np


def np_cylinder_afr(K, coeffs, ref_speed, cyl, ivo, fuel, speed, n_cyl):
    flow = np.polyval(np.asarray(coeffs, float), np.asarray(ivo, float)) * np.asarray(speed) / ref_speed
    kbar = 1e6 / 3600.0 * 120.0 / (np.asarray(speed) * n_cyl)
    return kbar * (1.0 + np.asarray(K, float)[np.asarray(cyl)]) * flow / np.asarray(fuel, float)


def np_simulate(K, c, T, delay, coeffs, ref_speed, cyl, ivo, fuel, speed, disc, warmup_cycles=3000):
    """Eqs. 1-12 as an explicit event loop; the history before event 0 repeats the first cycle.

    ``delay``: in events, one for all events or one per event (shape (n_events,)).

    ``cyl`` is 0-based. The sensor's state at event -1 comes from running the recursion
    ``warmup_cycles`` cycles on the repeated first cycle (not from a closed form).
    """
    K = np.asarray(K, float)
    n_cyl = len(K)
    L = np_cylinder_afr(K, coeffs, ref_speed, cyl, ivo, fuel, speed, n_cyl)
    n = len(L)

    def L_at(k):
        return L[k] if k >= 0 else L[k % n_cyl]

    def mix(k):
        return sum(c[j] * L_at(k - j) for j in range(len(c)))

    delays = np.broadcast_to(np.asarray(delay, float), (n,))  # one per event, or one for all

    def u(k, d):  # u(k - d)
        i_d = math.floor(d)
        f = d - i_d
        return (1 - f) * mix(k - i_d) + f * mix(k - i_d - 1)

    def step(y_prev, k, Ts):
        d = delays[max(k, 0)]  # the delay of event k (before event 0: event 0's)
        if disc == "tustin":
            a = (2 * T - Ts) / (2 * T + Ts)
            b = Ts / (2 * T + Ts)
            return a * y_prev + b * (u(k, d) + u(k - 1, d))
        alpha = math.exp(-Ts / T)
        return alpha * y_prev + (1 - alpha) * u(k - 1, d)

    Ts0 = 120.0 / (speed[0] * n_cyl)
    y = mix(-1)
    for k in range(-warmup_cycles * n_cyl, 0):  # k < 0: periodic history
        y = step(y, k, Ts0)
    out = np.empty(n)
    for k in range(n):
        y = step(y, k, 120.0 / (speed[k] * n_cyl))
        out[k] = y
    mixes = np.array([mix(k) for k in range(n)])
    return L, mixes, out


def np_steady_sets(log, settle_fraction):
    """The per-set statistics of steady identification as a loop over the log's sets (runs
    of one ``set`` id) and over each set's events: the settled part (the first
    ``ceil(settle_fraction * length)`` events skipped), kept where it holds at least one
    cycle with a sample in every phase (``event mod n_cyl``).

    **Returns:** dict of per kept set lists: ``ids``, ``skips``, ``lengths``, ``mean``,
    ``count`` (per phase), ``inputs`` (per phase: cylinder of its last event, 0-based, and
    the means of load, fuel and speed over the whole set), ``jump`` (largest |sample - the
    set's phase mean| over the cycle before the set), ``spread`` (largest relative deviation
    of an input from its phase mean, counted where above the load's tolerance); and
    ``scatter`` (squared deviations of the used samples from their phase means)."""
    n_cyl, n = log.n_cyl, log.n_events
    sets = []
    a = 0
    for i in range(1, n + 1):
        if i == n or log.set[i] != log.set[a]:
            sets.append((a, i))
            a = i
    out = {k: [] for k in ("ids", "skips", "lengths", "mean", "count", "inputs", "jump", "spread")}
    out["scatter"] = 0.0
    cols = (log.load, log.fuel_mg, log.speed_rpm)
    tols = (log.load_step_tolerance, 0.0, 0.0)
    for a, b in sets:
        skip = math.ceil(settle_fraction * (b - a))
        total, count = [0.0] * n_cyl, [0] * n_cyl
        for j in range(a + skip, b):
            if not np.isnan(log.afr_sensor[j]):
                total[log.event[j] % n_cyl] += log.afr_sensor[j]
                count[log.event[j] % n_cyl] += 1
        if b - a - skip < n_cyl or min(count) == 0:
            continue
        mean = [t / c for t, c in zip(total, count)]
        for j in range(a + skip, b):
            if not np.isnan(log.afr_sensor[j]):
                out["scatter"] += (log.afr_sensor[j] - mean[log.event[j] % n_cyl]) ** 2
        jump = 0.0
        for j in range(max(a - n_cyl, 0), a):
            if not np.isnan(log.afr_sensor[j]):
                jump = max(jump, abs(log.afr_sensor[j] - mean[log.event[j] % n_cyl]))
        cyl = [0] * n_cyl
        for j in range(a, b):
            cyl[log.event[j] % n_cyl] = int(log.cylinder[j]) - 1
        inputs, spread = [cyl], 0.0
        for col, tol in zip(cols, tols):
            s, c = [0.0] * n_cyl, [0] * n_cyl
            for j in range(a, b):
                s[log.event[j] % n_cyl] += float(col[j])
                c[log.event[j] % n_cyl] += 1
            m = [si / ci for si, ci in zip(s, c)]
            rel = max(abs(float(col[j]) - m[log.event[j] % n_cyl]) / abs(m[log.event[j] % n_cyl])
                      for j in range(a, b))
            spread = max(spread, rel if rel > tol else 0.0)
            inputs.append(m)
        for k, v in (("ids", int(log.set[a])), ("skips", skip), ("lengths", b - a), ("mean", mean),
                     ("count", count), ("inputs", inputs), ("jump", jump), ("spread", spread)):
            out[k].append(v)
    return out
