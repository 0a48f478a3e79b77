"""Identification data from event logs: steady-state sets and transient logs, as pytrees.

:class:`SteadyData` keeps, per steady set and exhaust phase, the mean and the count of the
settled sensor samples and the phase's inputs, plus the within-phase scatter. Because the
model is periodic in a settled set, the sum of squared errors over the set's samples is
``sum_p n_p (mean_p - yhat_p)^2 + sum_p sum_k (y_k - mean_p)^2``: the objective is exact
from these few numbers, and costs one closed-form steady state per set.

:class:`TransientData` keeps the whole log for the simulation objective (a missing sample
has weight 0).

Several data sets of different sizes are padded to one shape by :func:`stack_data` (padding
carries zero weight), so they can be searched in one vmapped call.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ..data.eventlog import EventLog, check_events
from ..errors import AfrjaxError
from ..plant.event_model import EventInputs


class SteadyData(NamedTuple):
    """Settled steady-state sets (a pytree; leaves may carry a batch axis).

    **Fields:**
    - ``cycle_inputs``: :class:`EventInputs`, each shape (n_sets, n_cyl): the inputs of the
      events of phase ``p = event mod n_cyl`` of each set (their per-phase means).
    - ``afr_mean``: shape (n_sets, n_cyl), mean settled sensor reading per phase [A/F].
    - ``count``: shape (n_sets, n_cyl), number of settled, non-missing samples per phase.
    - ``scatter``: shape (), sum of squared deviations of the samples from their phase mean.
    - ``n_samples``: shape (), total number of samples used.
    """

    cycle_inputs: EventInputs
    afr_mean: jax.Array
    count: jax.Array
    scatter: jax.Array
    n_samples: jax.Array


class TransientData(NamedTuple):
    """A whole log for the simulation objective (a pytree).

    **Fields:** ``inputs``: :class:`EventInputs`, each shape (n_events,);
    ``afr_sensor``: shape (n_events,), missing samples set to 0; ``weight``: shape
    (n_events,), 1 for a used sample, 0 for a missing or padded one; ``n_samples``: shape ();
    ``delay_scale``, ``delay_offset``: shape (n_events,), the delay each sample sees from the
    searched one, ``d_k = d * scale_k + offset_k`` (:func:`seen_delay_map`).
    """

    inputs: EventInputs
    afr_sensor: jax.Array
    weight: jax.Array
    n_samples: jax.Array
    delay_scale: jax.Array
    delay_offset: jax.Array


def seen_delay_map(log) -> tuple[np.ndarray, np.ndarray]:
    """How the delay each sample of ``log`` sees follows from one delay ``d`` in events at
    the log's mean event period and mean sampling phase (what an identification searches,
    :func:`afrjax.workflows.identify.log_sampling`): the physical delay is the same in
    seconds, so ``d_k = d * scale_k + offset_k`` with ``scale_k = Ts_mean / Ts_k`` and
    ``offset_k = phase_mean / ev * scale_k - phase_k / ev`` (``ev = 720 / n_cyl``); 1 and 0
    at one speed and phase. **Returns:** ``(scale, offset)``, each shape (n_events,)."""
    ev = 720.0 / log.n_cyl
    speed = np.asarray(log.speed_rpm, dtype=float)
    scale = speed / float(np.mean(speed))  # Ts_mean / Ts_k
    phase = log.phase_deg()
    return scale, float(np.mean(phase)) / ev * scale - phase / ev


@dataclass(frozen=True)
class DataInfo:
    """What :func:`steady_data` / :func:`transient_data` found (plain Python, not traced)."""

    kind: str
    n_events: int
    n_samples: int
    n_sets: int = 0
    set_ids: tuple[int, ...] = ()
    settle_events: tuple[int, ...] = ()
    min_set_events: int = 0
    warnings: list[str] = field(default_factory=list)
    #: per set (steady data): events in its settled part
    window_events: tuple[int, ...] = ()
    #: per set: the largest change of a phase's sensor mean into the set [A/F] (from the
    #: cycle before the set; 0 where the set starts the log): the step the sensor settles from
    jump_afr: tuple[float, ...] = ()
    #: the samples' scatter about their set's phase means (std) [A/F]
    noise_afr: float = 0.0
    #: the steady objective's fitness (eq. 17, 100 x RMSE) of a model with no cylinder
    #: differences at all: each set's sensor mean at every phase (:func:`no_pattern_fitness`)
    fitness_no_pattern: float = float("nan")


def steady_data(log: EventLog, *, settle_fraction: float = 0.5, dtype=None
                ) -> tuple[SteadyData, DataInfo]:
    """Per-set, per-phase statistics of the settled part of each steady set.

    **Arguments:** ``log``: an :class:`EventLog` with a ``set`` column; ``settle_fraction``:
    the fraction of each set's events (from its start) skipped while the sensor settles.

    **Returns:** ``(SteadyData, DataInfo)``. A set with less than one settled cycle with a
    sample in every phase is left out; none left gives a one-line :class:`AfrjaxError`.
    """
    n_cyl = log.n_cyl
    check_events(log, 2 * n_cyl, "identification")
    if not 0.0 <= settle_fraction < 1.0:
        raise AfrjaxError(f"settle_fraction must lie in [0, 1), got {settle_fraction}")
    if log.set is None:
        raise AfrjaxError(f"{log.source}: no steady sets (no 'set' column); use "
                          f"identify.objective=simulate for a transient log")
    set_col = np.asarray(log.set)
    n = log.n_events
    starts = np.concatenate([[0], np.nonzero(np.diff(set_col))[0] + 1])
    lengths = np.diff(np.append(starts, n))
    n_skip = np.ceil(settle_fraction * lengths).astype(int)
    # every event's segment (a run of one set id) and its (segment, phase) cell; the
    # statistics of all cells in one pass (bincount sums each cell in event order)
    seg = np.repeat(np.arange(len(starts)), lengths)
    phase = np.asarray(log.event) % n_cyl
    cell = seg * n_cyl + phase
    n_cells = len(starts) * n_cyl
    y = np.asarray(log.afr_sensor, dtype=float)
    used = (np.arange(n) - starts[seg] >= n_skip[seg]) & ~np.isnan(y)  # settled, with a sample
    cnt_all = np.bincount(cell[used], minlength=n_cells).astype(float).reshape(-1, n_cyl)
    keep = ((lengths - n_skip) >= n_cyl) & np.all(cnt_all > 0, axis=1)
    ids, jumps, unsteady, warn = [], [], [], []
    if keep.any():
        with np.errstate(invalid="ignore", divide="ignore"):  # cells of segments left out
            mean_all = (np.bincount(cell[used], weights=y[used], minlength=n_cells).reshape(-1, n_cyl)
                        / cnt_all)
        kept_event = keep[seg] & used
        dev2 = (y[kept_event] - mean_all.reshape(-1)[cell[kept_event]]) ** 2
        scatter = float(np.sum(dev2))
        # the cycle before a set: where its sensor settles from (none before the log's start)
        k = np.nonzero(keep)[0]
        before = starts[k][:, None] - n_cyl + np.arange(n_cyl)
        inside = before >= 0
        b = np.where(inside, before, 0)
        yb = y[b]
        gap = np.abs(yb - mean_all[k[:, None], phase[b]])
        gap = np.where(inside & ~np.isnan(yb), gap, 0.0)
        jumps = [float(v) for v in gap.max(axis=1)]
        # the phases' inputs over the whole set (settling included)
        n_ev = np.bincount(cell, minlength=n_cells)
        cols = (log.load, log.fuel_mg, log.speed_rpm)  # the air path's load: valve duration or air charge
        tols = (log.load_step_tolerance, 0.0, 0.0)  # within-set variation tolerated without a warning
        row, spread = [], np.zeros(len(starts))
        for col, tol in zip(cols, tols):
            v = np.asarray(col, dtype=float)
            with np.errstate(invalid="ignore", divide="ignore"):  # cells of segments left out
                m = np.bincount(cell, weights=v, minlength=n_cells) / n_ev
                rel = np.maximum.reduceat(np.abs(v - m[cell]) / np.abs(m[cell]), starts)
            spread = np.maximum(spread, np.where(rel > tol, rel, 0.0))
            row.append(m.reshape(-1, n_cyl)[k])
        ids = [int(set_col[starts[i]]) for i in k]
        unsteady = [(ids[j], float(spread[i])) for j, i in enumerate(k) if spread[i] > 1e-6]
        # each phase's cylinder: that of the set's last event of the phase
        rev = cell[::-1]
        cells, first = np.unique(rev, return_index=True)
        cyl_of = np.zeros(n_cells, dtype=np.int32)
        cyl_of[cells] = (np.asarray(log.cylinder) - 1)[n - 1 - first]
        cyl = cyl_of.reshape(-1, n_cyl)[k]
        means, counts = mean_all[k], cnt_all[k]
        skips, lengths = [int(v) for v in n_skip[k]], [int(v) for v in lengths[k]]
    if not ids:
        raise AfrjaxError(f"{log.source}: no steady sets with a settled cycle (settle_fraction="
                          f"{settle_fraction:g} of each set is skipped; sets need at least "
                          f"{n_cyl} settled events with a sample in every phase)")
    if unsteady:
        sid, spread = max(unsteady, key=lambda t: t[1])
        warn.append(f"{len(unsteady)} set(s) are not steady: their inputs vary within a phase "
                    f"(worst: set {sid}, {spread:.2g} relative); their per-phase means are used")
    f = lambda x: _host(x, dtype)
    load, fuel, speed = row
    n_samples = int(np.sum(counts))
    emvt = log.air_path == "emvt"
    data = SteadyData(EventInputs(np.asarray(cyl, np.int32), f(load) if emvt else None, f(fuel), f(speed),
                                  None if emvt else f(load)),
                      f(means), f(counts), f(scatter), f(n_samples))
    dof = max(n_samples - n_cyl * len(ids), 1)
    info = DataInfo("steady", log.n_events, n_samples, len(ids), tuple(ids), tuple(skips),
                    min(lengths), warn, tuple(n - k for n, k in zip(lengths, skips)), tuple(jumps),
                    float(np.sqrt(scatter / dof)), no_pattern_fitness(means, counts, scatter))
    return data, info


def no_pattern_fitness(afr_mean, count, scatter: float) -> float:
    """The steady objective's fitness (eq. 17, ``100 * RMSE``) of the model without any
    cylinder differences: every phase of a set at the set's mean sensor reading (a free
    level per set). A model that fits worse than this explains none of the cylinders.

    **Arguments:** ``afr_mean``, ``count``: shape (n_sets, n_cyl), the settled phase means
    [A/F] and their numbers of samples; ``scatter``: the samples' squared deviations from
    their phase means, summed [(A/F)^2]. **Returns:** the fitness (numpy, on the host).
    """
    m, c = np.asarray(afr_mean, float), np.asarray(count, float)
    level = np.sum(m * c, axis=1, keepdims=True) / np.sum(c, axis=1, keepdims=True)
    return float(100.0 * np.sqrt((np.sum(c * (m - level) ** 2) + float(scatter)) / np.sum(c)))


def _host(x, dtype):
    """A data field as a host array in ``dtype`` (default: JAX's float): no JAX program per
    field in a new process; the fields enter the programs as arguments."""
    return np.asarray(x, dtype=dtype if dtype is not None else jnp.result_type(float))


def transient_data(log: EventLog, *, dtype=None) -> tuple[TransientData, DataInfo]:
    """The whole log for the simulation objective. **Returns:** ``(TransientData, DataInfo)``."""
    n_cyl = log.n_cyl
    check_events(log, 2 * n_cyl, "identification")
    y = np.asarray(log.afr_sensor, dtype=float)
    ok = ~np.isnan(y)
    if ok.sum() < n_cyl:
        raise AfrjaxError(f"{log.source}: too few sensor samples ({int(ok.sum())}) for identification")
    f = lambda x: _host(x, dtype)
    inputs = log.inputs(dtype)
    scale, offset = seen_delay_map(log)
    data = TransientData(inputs, f(np.where(ok, y, 0.0)), f(ok.astype(float)), f(int(ok.sum())), f(scale), f(offset))
    n_sets = 0 if log.set is None else len(np.unique(log.set))
    return data, DataInfo("transient", log.n_events, int(ok.sum()), n_sets)


def _pad_axis(x, n: int, axis: int, mode: str):
    x = np.asarray(x)
    extra = n - x.shape[axis]
    if extra == 0:
        return x
    if mode == "zero":
        pad = np.zeros(x.shape[:axis] + (extra,) + x.shape[axis + 1:], x.dtype)
    elif mode == "last":  # the last entry again (valid inputs; their weight is 0)
        pad = np.take(x, np.full(extra, x.shape[axis] - 1), axis=axis)
    else:  # "repeat": the first entries again
        pad = np.take(x, np.arange(extra) % x.shape[axis], axis=axis)
    return np.concatenate([x, pad], axis=axis)


def stack_data(datas: list) -> SteadyData | TransientData:
    """Stack data sets of one kind along a new leading axis, padding to the largest.

    Steady sets are padded with copies of the first sets with count 0; transient logs at
    the end with their last event repeated, weight 0 (the model is causal, so the padding
    does not change the predictions at the used samples). Leaves are numpy arrays.
    """
    if not datas:
        raise AfrjaxError("no data sets to stack")
    kinds = {type(d) for d in datas}
    if len(kinds) != 1:
        raise AfrjaxError("cannot stack steady and transient data sets together")
    d0 = datas[0]
    if isinstance(d0, SteadyData):
        n = max(d.afr_mean.shape[0] for d in datas)
        def pad(d):
            ci = jax.tree.map(lambda x: _pad_axis(x, n, 0, "repeat"), d.cycle_inputs)
            return SteadyData(ci, _pad_axis(d.afr_mean, n, 0, "repeat"),
                              _pad_axis(d.count, n, 0, "zero"), np.asarray(d.scatter),
                              np.asarray(d.n_samples))
    else:
        n = max(d.afr_sensor.shape[0] for d in datas)
        def pad(d):
            ins = jax.tree.map(lambda x: _pad_axis(x, n, 0, "last"), d.inputs)
            return TransientData(ins, _pad_axis(d.afr_sensor, n, 0, "zero"),
                                 _pad_axis(d.weight, n, 0, "zero"), np.asarray(d.n_samples),
                                 _pad_axis(d.delay_scale, n, 0, "last"), _pad_axis(d.delay_offset, n, 0, "last"))
    padded = [pad(d) for d in datas]
    return jax.tree.map(lambda *xs: np.stack(xs), *padded)  # host arrays: the callers place them

