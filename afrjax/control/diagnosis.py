"""Cylinder-imbalance diagnosis: an index per cylinder and for the engine, and its rates.

The monitor's question: *is one cylinder more than X % rich or lean?* From the observer's
estimates over a window of cycles, each cylinder's **imbalance index** is its A/F relative
to the mean of the *other* cylinders, ``I_i = L_i / mean_{j != i} L_j - 1`` (a single faulty
cylinder is not diluted by its own share of the mean); the **engine index** is
``max_i |I_i|``, and the monitor flags the engine when it exceeds the threshold ``X``.
With the balancing on, the estimates at the base commands
(:attr:`~afrjax.control.closed_loop.LoopTrace.afr_est_base`) are used: the corrections
hide the imbalance from the A/F, not from the estimate of what the engine would do
without them.

:func:`diagnosis_study` measures the monitor on simulated engines: healthy ones (``K_i``
and injector deviations drawn with a realistic spread) and faulty ones (one cylinder's
injector off by a given size, random cylinder and sign), all in one ``vmap``-ed call per
group. The threshold is chosen on one set of seeds (:func:`choose_threshold`) and the
detection and false-alarm rates are measured on the held-back seeds.
"""
from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ..plant.event_step import EventPlant
from .problem import BalanceProblem, run_batch


def imbalance_index(afr, window_cycles: int):
    """Per-cylinder and engine imbalance index from estimates over cycles.

    **Arguments:** ``afr``: shape (..., n_cycles, n_cyl), cylinder order (e.g.
    ``LoopTrace.afr_est_base``); ``window_cycles``: the last cycles averaged.

    **Returns:** ``(index, engine_index)``: shapes (..., n_cyl) and (...), fractions.
    """
    afr = jnp.asarray(afr)
    n_cyl = afr.shape[-1]
    m = jnp.mean(afr[..., -window_cycles:, :], axis=-2)
    others = (jnp.sum(m, axis=-1, keepdims=True) - m) / (n_cyl - 1)
    index = m / others - 1.0
    return index, jnp.max(jnp.abs(index), axis=-1)


def choose_threshold(healthy, faulty) -> float:
    """The threshold on the engine index that best separates two training sets.

    Maximises ``detection rate - false-alarm rate`` (Youden's J) over the midpoints between
    sorted values; among equally good ones the middle of the best run (the widest margin
    when the sets separate). **Arguments:** 1-d arrays. **Returns:** the threshold.
    """
    h = np.sort(np.asarray(healthy, dtype=float))
    f = np.sort(np.asarray(faulty, dtype=float))
    if h.max() < f.min():  # separable: the middle of the gap
        return float(0.5 * (h.max() + f.min()))
    values = np.unique(np.concatenate([h, f]))
    cand = np.concatenate([[values[0] - 1e-9], 0.5 * (values[1:] + values[:-1]), [values[-1] + 1e-9]])
    det = 1.0 - np.searchsorted(f, cand, side="right") / len(f)
    fa = 1.0 - np.searchsorted(h, cand, side="right") / len(h)
    j = det - fa
    best = np.flatnonzero(j >= j.max() - 1e-12)
    return float(cand[best[len(best) // 2]])


def rates(healthy, faulty, threshold: float) -> tuple[float, float]:
    """``(detection rate, false-alarm rate)``: shares of faulty / healthy indices above the threshold."""
    return (float(np.mean(np.asarray(faulty) > threshold)), float(np.mean(np.asarray(healthy) > threshold)))


class EngineSet(NamedTuple):
    """Drawn engines (numpy, cylinder order): ``K``, ``injector_deviation`` shape
    (n, n_cyl); ``faulty_cylinder`` shape (n,), 0-based, -1 for healthy; ``fault`` shape
    (n,), the signed injector offset of the faulty cylinder (0 for healthy)."""

    K: np.ndarray
    injector_deviation: np.ndarray
    faulty_cylinder: np.ndarray
    fault: np.ndarray


def draw_engines(key: jax.Array, n: int, n_cyl: int, *, k_spread: float, injector_spread: float,
                 fault_size: float = 0.0) -> EngineSet:
    """``n`` engines: ``K_i ~ N(0, k_spread)``, injector deviations ``~ N(0, injector_spread)``
    (both clipped to +-3 spreads); with ``fault_size > 0`` one random cylinder's injector
    is also off by ``+-fault_size`` (random sign). **Returns:** :class:`EngineSet`."""
    k1, k2, k3, k4 = jax.random.split(key, 4)
    K = k_spread * np.clip(np.asarray(jax.random.normal(k1, (n, n_cyl))), -3, 3)
    dev = injector_spread * np.clip(np.asarray(jax.random.normal(k2, (n, n_cyl))), -3, 3)
    if fault_size > 0:
        cyl = np.asarray(jax.random.randint(k3, (n,), 0, n_cyl))
        sign = np.where(np.asarray(jax.random.bernoulli(k4, 0.5, (n,))), 1.0, -1.0)
        fault = sign * fault_size
        dev[np.arange(n), cyl] += fault
    else:
        cyl, fault = np.full(n, -1), np.zeros(n)
    return EngineSet(K, dev, cyl, fault)


def engine_batch(problem: BalanceProblem, engines: EngineSet):
    """The problem's plant with the engines' ``K`` and injector deviations, and its ``vmap`` axes."""
    p = problem.plant_params
    dtype = jnp.result_type(float)
    K = jnp.asarray(engines.K, dtype)
    dev = jnp.asarray(engines.injector_deviation, dtype)
    if not isinstance(p, EventPlant):  # the reference engine
        none = jax.tree_util.tree_map(lambda _: None, p)
        return p._replace(K=K, injector_deviation=dev), none._replace(K=0, injector_deviation=0)
    K_eff = (1.0 + K) / (1.0 + dev) - 1.0  # the event model has no injectors: fold into K
    params = p.params._replace(K=K_eff)
    none = jax.tree_util.tree_map(lambda _: None, p)
    return p._replace(params=params), none._replace(params=none.params._replace(K=0))


def engine_indices(problem: BalanceProblem, engines: EngineSet, key: jax.Array, *,
                   window_cycles: int, balancing: bool = False):
    """Run the engines (one ``vmap``-ed call) and return their indices (numpy).

    Without balancing the per-cylinder gains are zero (the global lambda loop still runs).
    **Returns:** ``(index (n, n_cyl), engine_index (n,))``.
    """
    gains = problem.gains if balancing else problem.gains._replace(
        ki=jnp.zeros_like(problem.gains.ki), kp=jnp.zeros_like(problem.gains.kp))
    plant, axes = engine_batch(problem, engines)
    keys = jax.random.split(key, engines.K.shape[0])
    trace = run_batch(problem, keys, plant_params=plant, plant_axes=axes, gains=gains)
    index, engine = imbalance_index(trace.afr_est_base, window_cycles)
    return np.asarray(index), np.asarray(engine)


class DiagnosisResult(NamedTuple):
    """``report``: the rates and the threshold (a JSON-ready dict, see
    :func:`diagnosis_study`); ``engine_index``: group name -> shape (n_engines,), the engine
    indices (numpy)."""

    report: dict
    engine_index: dict


class DiagnosisSettings(NamedTuple):
    """Settings of :func:`diagnosis_study` (the meaning of each field is that of
    :class:`afrjax.config.DiagnosisConfig`; read by
    :func:`afrjax.workflows.models.diagnosis_settings_from_config`).

    **Fields:** ``n_engines``, ``k_spread``, ``injector_spread``, ``fault_sizes`` (tuple),
    ``n_cycles``, ``window_cycles``, ``train_fraction``, ``threshold`` (None: chosen on the
    training engines), ``balancing``.
    """

    n_engines: int
    k_spread: float
    injector_spread: float
    fault_sizes: tuple
    n_cycles: int
    window_cycles: int
    train_fraction: float
    threshold: float | None
    balancing: bool


def diagnosis_study(problem: BalanceProblem, dcfg: DiagnosisSettings, key: jax.Array) -> DiagnosisResult:
    """Detection and false-alarm rates of the imbalance monitor on simulated engines.

    **Arguments:** ``problem``: a :class:`~afrjax.control.problem.BalanceProblem` built
    with ``n_cycles = dcfg.n_cycles``; ``dcfg``: :class:`DiagnosisSettings`;
    ``key``: PRNG key.

    **Returns:** :class:`DiagnosisResult`; its report holds ``threshold`` (chosen on the
    training seeds, or the configured one), ``held_back`` per group (``healthy``: false-alarm rate; each fault size:
    detection rate and the share of detections naming the right cylinder), the same on
    the training seeds, the index distributions (quantiles), and the group sizes.
    """
    n_cyl = problem.settings.n_cyl
    n = int(dcfg.n_engines)
    n_train = max(1, min(n - 1, int(round(n * float(dcfg.train_fraction)))))
    groups = {"healthy": 0.0, **{f"fault_{100 * s:g}pct": float(s) for s in dcfg.fault_sizes}}
    keys = jax.random.split(key, 2 * len(groups))
    results = {}
    for g, (name, size) in enumerate(groups.items()):
        engines = draw_engines(keys[2 * g], n, n_cyl, k_spread=dcfg.k_spread,
                               injector_spread=dcfg.injector_spread, fault_size=size)
        index, engine = engine_indices(problem, engines, keys[2 * g + 1],
                                       window_cycles=int(dcfg.window_cycles), balancing=bool(dcfg.balancing))
        results[name] = (engines, index, engine)
    healthy = results["healthy"][2]
    faulty_names = [k for k in groups if k != "healthy"]
    if dcfg.threshold is not None:
        threshold, chosen = float(dcfg.threshold), "configured"
    else:
        train_faulty = np.concatenate([results[k][2][:n_train] for k in faulty_names])
        threshold, chosen = choose_threshold(healthy[:n_train], train_faulty), "training seeds"

    def evaluate(sl):
        out = {"healthy": {"false_alarm_rate": float(np.mean(healthy[sl] > threshold)),
                           "n": int(len(healthy[sl]))}}
        for k in faulty_names:
            engines, index, engine = results[k]
            detection, _ = rates(healthy[sl], engine[sl], threshold)
            flagged = engine[sl] > threshold
            named = np.argmax(np.abs(index[sl]), axis=1) == engines.faulty_cylinder[sl]
            out[k] = {"detection_rate": detection,
                      "right_cylinder_rate": float(np.mean(named[flagged])) if flagged.any() else float("nan"),
                      "n": int(len(engine[sl]))}
        return out

    quant = lambda x: {q: float(np.quantile(x, q)) for q in (0.0, 0.5, 0.95, 1.0)}
    report = {"threshold": threshold, "threshold_from": chosen, "n_train_per_group": n_train,
              "n_held_back_per_group": n - n_train, "held_back": evaluate(slice(n_train, None)),
              "training": evaluate(slice(0, n_train)),
              "engine_index_quantiles": {k: quant(results[k][2]) for k in groups},
              "window_cycles": int(dcfg.window_cycles), "n_cycles": problem.settings.n_cycles,
              "balancing": bool(dcfg.balancing)}
    return DiagnosisResult(report, {k: results[k][2] for k in groups})
