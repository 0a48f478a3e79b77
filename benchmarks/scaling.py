"""How cost grows with the work: population size, events, data sets, devices.

Each curve is timed after compilation (best of a few calls) and saved as a PNG; a record
per curve gives the points and the fitted log-log slope (1.0 = linear growth).

- population: one DE run (40 steady sets, 100 generations) against the population size;
- events: the batched observer (64 logs) against the number of events per log;
- data sets: DE (30 generations) + polish over many data sets in one call;
- devices: that data-set batch sharded over 1 and over 2 CPU devices.
"""
from __future__ import annotations

import os
import time

os.environ.setdefault("XLA_FLAGS", "--xla_force_host_platform_device_count=2")

import jax  # noqa: E402
import numpy as np  # noqa: E402

from afrjax.config import load_config  # noqa: E402
from afrjax.workflows.scenarios import simulate_log  # noqa: E402
from afrjax.identify import batch_mesh  # noqa: E402

from ._util import block  # noqa: E402
from .identify import DE, AfrjaxSearch, many_logs  # noqa: E402


def _best(fn, repeat: int = 2) -> float:
    block(fn())
    best = float("inf")
    for _ in range(repeat):
        t0 = time.perf_counter()
        block(fn())
        best = min(best, time.perf_counter() - t0)
    return best


def _slope(x, y) -> float:
    return float(np.polyfit(np.log(x), np.log(y), 1)[0])


def _curve(name, x, y, unit, **extra) -> dict:
    return {"job": f"scaling: {name}", "afrjax_s": float(y[-1]), "peer_s": None, "ratio": None,
            "x": [float(v) for v in x], "seconds": [float(v) for v in y], "x_unit": unit,
            "loglog_slope": _slope(x, y), **extra}


def run(quick: bool = False, out_dir: str | None = None) -> list[dict]:
    cfg0 = load_config([])
    key = jax.random.PRNGKey(0)
    records = []
    # population size
    log = simulate_log(cfg0)
    smoke = quick == "smoke"  # the harness's own check: smallest sizes
    pops = [16, 32] if smoke else [16, 64] if quick else [16, 32, 64, 128, 256]
    times = []
    for P in pops:
        search = AfrjaxSearch(load_config([*DE, f"identify.population_size={P}"]), [log], key)
        times.append(_best(lambda: search(100, 0)))
    records.append(_curve("population size", pops, times, "members", generations=100, data="40 steady sets"))
    # events per log (observer batch)
    from .observer import _model, _readings
    from afrjax.observer import initial_state, kalman_filter_batch, phase_index

    model = _model()
    n_logs = 8 if smoke else 64
    events = [200, 400] if smoke else [1000, 4000] if quick else [1000, 2000, 5000, 10000, 20000]
    times = []
    for n in events:
        Y = np.asarray(_readings(n_logs, n))  # (logs, events)
        ph = phase_index(model, np.tile(np.array([0, 2, 3, 1]), n // 4))
        inits = jax.vmap(lambda y: initial_state(model, y, 4))(Y)
        f = jax.jit(lambda y, i: kalman_filter_batch(model, y, ph, i).mean)
        times.append(_best(lambda: f(Y, inits)))
    records.append(_curve("events per log", events, times, "events", logs=n_logs, observer="augmented, full filter"))
    # data sets in one call, and devices
    cfg = load_config(DE)
    n_sets = [2, 4] if smoke else [4, 32] if quick else [4, 16, 64, 256, 1000]
    logs = many_logs(cfg0, max(n_sets))
    times, one_dev = [], []
    mesh1 = batch_mesh(jax.devices()[:1])
    for n in n_sets:
        search = AfrjaxSearch(cfg, logs[:n], key)
        times.append(_best(lambda: search(30, 10), repeat=1))
        one_dev.append(_best(lambda: search(30, 10, mesh=mesh1), repeat=1))
    records.append(_curve("data sets per call", n_sets, times, "data sets", generations=30, polish_steps=10,
                          devices=len(jax.devices())))
    records.append({"job": "scaling: devices", "afrjax_s": float(times[-1]), "peer_s": float(one_dev[-1]),
                    "ratio": float(one_dev[-1] / times[-1]), "x": [1, len(jax.devices())],
                    "seconds": [float(one_dev[-1]), float(times[-1])], "x_unit": "devices",
                    "data_sets": n_sets[-1], "one_device_s": [float(v) for v in one_dev],
                    "note": "peer = the same batch on one device; ratio > 1: the sharded call is faster"})
    if out_dir is not None:
        plot(records, out_dir)
    return records


def plot(records: list[dict], out_dir: str) -> list[str]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = []
    curves = [r for r in records if r["job"].startswith("scaling:") and r["job"] != "scaling: devices"]
    fig, axes = plt.subplots(1, len(curves) + 1, figsize=(4.2 * (len(curves) + 1), 3.8))
    for ax, r in zip(axes, curves):
        x, y = np.asarray(r["x"]), np.asarray(r["seconds"])
        ax.loglog(x, y, "o-", label=f"measured (slope {r['loglog_slope']:.2f})")
        ax.loglog(x, y[0] * x / x[0], "k:", lw=1, label="linear")
        ax.set_xlabel(r["x_unit"])
        ax.set_ylabel("time after compilation [s]")
        ax.set_title(r["job"].removeprefix("scaling: "))
        ax.grid(alpha=0.3, which="both")
        ax.legend(fontsize=8)
    dev = next(r for r in records if r["job"] == "scaling: devices")
    ax = axes[-1]
    ax.bar(["1 device", f"{dev['x'][1]} devices"], dev["seconds"])
    ax.set_ylabel("time after compilation [s]")
    ax.set_title(f"devices ({dev['data_sets']} data sets)")
    fig.suptitle("afrjax: cost against the size of the work (CPU)")
    fig.tight_layout()
    path = os.path.join(out_dir, "scaling.png")
    fig.savefig(path, dpi=110)
    plt.close(fig)
    names.append(path)
    return names
