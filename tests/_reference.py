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
