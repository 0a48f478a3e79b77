"""The plain scipy peer of ``afrjax identify``: numpy closed form + scipy's DE, nothing else.

    python benchmarks/scipy_identify.py LOG.csv [LOG2.csv ...] --out P.json|DIR

What a calibration engineer would write instead of afrjax (issue 18): read the event-log
CSV, reduce each steady set's settled half to per-phase means (as
:func:`afrjax.identify.datasets.steady_data` does), evaluate eq. 17 for a whole population
at once through the closed-form periodic steady state (numpy FFTs over one cycle), and run
``scipy.optimize.differential_evolution(vectorized=True, polish=True)`` with scipy's
defaults otherwise, to its own convergence. The sensor is known (the config's defaults:
``time_constant_s`` 0.05, ``delay_events`` 2, ``zoh``; the paper's air-flow cubic at
1600 rpm); K and c are identified in afrjax's unit-cube parametrisation (K in
``identify.K_bounds`` = [-0.2, 0.2], c by stick-breaking). Imports numpy and scipy only, so
its whole-process time is the peer's start-up as well as its work. With several logs it
writes ``DIR/<log name>.json`` per log, in one process.

:class:`NumpySteadyObjective` is also the peer of :mod:`benchmarks.identify`.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np

AIRFLOW_COEFFS = (-0.0000209, 0.00444, 0.31, 7.0848)  # afrjax.paper.PAPER_AIRFLOW_COEFFS
AIRFLOW_SPEED_RPM = 1600.0
K_BOUNDS = (-0.2, 0.2)
N_CYL = 4


class NumpySteadyObjective:
    """Eq. 17 on steady sets for a population at once (numpy; ``u`` of shape (D, S)).

    ``data``: per-set statistics with the fields of afrjax's ``SteadyData``
    (``cycle_inputs.cylinder/ivo_duration_deg/fuel_mg/speed_rpm``, ``afr_mean``, ``count``,
    each (n_sets, 4); ``scatter``, ``n_samples``); ``space``: ``lower``, ``upper``,
    ``time_constant_s``, ``delay_events``, ``airflow_coeffs``, ``airflow_speed_rpm``.
    """

    def __init__(self, data, space, discretisation: str = "zoh"):
        ci = data.cycle_inputs
        self.cyl = np.asarray(ci.cylinder)
        speed = np.asarray(ci.speed_rpm).mean(axis=1, keepdims=True)
        coeffs = np.asarray(space.airflow_coeffs)
        flow = np.polyval(coeffs, np.asarray(ci.ivo_duration_deg)) * speed / float(space.airflow_speed_rpm)
        self.base = 1e6 / 3600 * 120 / (speed * 4) * flow / np.asarray(ci.fuel_mg)  # (n_sets, 4)
        self.mean = np.asarray(data.afr_mean)
        self.count = np.asarray(data.count)
        self.scatter = float(data.scatter)
        self.n = float(data.n_samples)
        self.lower = np.asarray(space.lower)
        self.upper = np.asarray(space.upper)
        T, d = float(space.time_constant_s), float(space.delay_events)
        ts = 120.0 / (float(speed.mean()) * 4)
        z = np.exp(2j * np.pi * np.arange(4) / 4)
        i, f = np.floor(d), d - np.floor(d)
        D = ((1 - f) + f / z) * z ** (-i)
        if discretisation == "zoh":
            a = np.exp(-ts / T)
            S = (1 - a) / z / (1 - a / z)
        else:
            a, b = (2 * T - ts) / (2 * T + ts), ts / (2 * T + ts)
            S = b * (1 + 1 / z) / (1 - a / z)
        self.DS = D * S
        self.zpow = z[None, :] ** (-np.arange(4)[:, None])  # (tap j, harmonic m)

    def params(self, u):
        x = self.lower[:, None] + u * (self.upper - self.lower)[:, None]
        K, s = x[:4].T, x[4:].T  # (S, 4), (S, 3)
        rem = np.concatenate([np.ones((s.shape[0], 1)), np.cumprod(1 - s, axis=1)], axis=1)
        c = np.concatenate([s, np.ones((s.shape[0], 1))], axis=1) * rem
        return K, c

    def __call__(self, u):
        u = np.atleast_2d(u.T).T if u.ndim == 1 else u
        K, c = self.params(u)
        afr = self.base[None] * (1 + K[:, self.cyl])  # (S, n_sets, 4)
        H = (c @ self.zpow) * self.DS[None]  # (S, 4)
        yhat = np.real(np.fft.ifft(np.fft.fft(afr, axis=-1) * H[:, None, :], axis=-1))
        sse = np.sum(self.count * (self.mean - yhat) ** 2, axis=(1, 2)) + self.scatter
        return 100 * np.sqrt(sse / self.n)


def read_log(path) -> dict[str, np.ndarray]:
    """The columns of an afrjax event-log CSV (``# key: value`` lines, a header, rows)."""
    lines = [ln for ln in Path(path).read_text(encoding="utf-8-sig").splitlines()
             if ln.strip() and not ln.startswith("#")]
    header = lines[0].split(",")
    values = np.array([[float(v) if v else np.nan for v in ln.split(",")] for ln in lines[1:]])
    return {name: values[:, j] for j, name in enumerate(header)}


def steady_sets(cols: dict[str, np.ndarray], settle_fraction: float = 0.5):
    """Per-set, per-phase means of the settled part of each set (afrjax's ``steady_data``)."""
    sets, y = cols["set"], cols["afr_sensor"]
    phase = cols["event"].astype(int) % N_CYL
    starts = np.concatenate([[0], np.nonzero(np.diff(sets))[0] + 1])
    stops = np.concatenate([starts[1:], [len(sets)]])
    rows, means, counts, scatter = [], [], [], 0.0
    for a, b in zip(starts, stops):
        sl = slice(a + int(np.ceil(settle_fraction * (b - a))), b)
        ph, ys = phase[sl], y[sl]
        ok = ~np.isnan(ys)
        cnt = np.bincount(ph[ok], minlength=N_CYL).astype(float)
        if np.any(cnt == 0):
            continue
        mean = np.bincount(ph[ok], weights=ys[ok], minlength=N_CYL) / cnt
        scatter += float(np.sum((ys[ok] - mean[ph[ok]]) ** 2))
        ph_all = phase[a:b]
        per_phase = lambda v: np.bincount(ph_all, weights=v[a:b], minlength=N_CYL) / np.bincount(ph_all, minlength=N_CYL)
        cyl = np.zeros(N_CYL, int)
        cyl[ph_all] = cols["cylinder"][a:b].astype(int) - 1
        rows.append((cyl, per_phase(cols["ivo_duration_deg"]), per_phase(cols["fuel_mg"]),
                     per_phase(cols["speed_rpm"])))
        means.append(mean)
        counts.append(cnt)
    cyl, ivo, fuel, speed = (np.stack([r[i] for r in rows]) for i in range(4))
    inputs = SimpleNamespace(cylinder=cyl, ivo_duration_deg=ivo, fuel_mg=fuel, speed_rpm=speed)
    return SimpleNamespace(cycle_inputs=inputs, afr_mean=np.stack(means), count=np.stack(counts),
                           scatter=scatter, n_samples=float(np.sum(counts)))


def identify(path, *, time_constant_s: float = 0.05, delay_events: float = 2.0, seed: int = 0) -> dict:
    """K and c of one log by scipy's DE (vectorised, polished). **Returns:** a dict."""
    from scipy.optimize import differential_evolution

    space = SimpleNamespace(lower=np.array([K_BOUNDS[0]] * 4 + [0.0] * 3),
                            upper=np.array([K_BOUNDS[1]] * 4 + [1.0] * 3),
                            time_constant_s=time_constant_s, delay_events=delay_events,
                            airflow_coeffs=AIRFLOW_COEFFS, airflow_speed_rpm=AIRFLOW_SPEED_RPM)
    obj = NumpySteadyObjective(steady_sets(read_log(path)), space)
    t0 = time.perf_counter()
    res = differential_evolution(obj, [(0.0, 1.0)] * 7, vectorized=True, updating="deferred",
                                 polish=True, rng=seed)
    de_s = time.perf_counter() - t0
    K, c = obj.params(np.clip(res.x, 0.0, 1.0)[:, None])
    return {"c": c[0].tolist(), "K": K[0].tolist(), "time_constant_s": time_constant_s,
            "delay_events": delay_events, "discretisation": "zoh", "fitness": float(res.fun),
            "source": str(path), "generations": int(res.nit), "de_s": de_s}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("logs", nargs="+", metavar="LOG.csv")
    p.add_argument("--out", required=True, help="P.json (one log) or a folder (several)")
    args = p.parse_args(argv)
    out = Path(args.out)
    for log in args.logs:
        target = out / f"{Path(log).stem}.json" if len(args.logs) > 1 else out
        target.parent.mkdir(parents=True, exist_ok=True)
        target.write_text(json.dumps(identify(log), indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
