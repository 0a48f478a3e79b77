"""The scheduled observer: the parameters of a speed x load map, event by event (issue 17).

With a :class:`~afrjax.paramsmap.ParamsMap` the observer is a linear-parameter-varying
Kalman filter: at every event the map is interpolated (bilinear, clamped,
:func:`afrjax.paramsmap.interpolate`) at the event's speed and load (:func:`event_load`),
and the event's model is built from those taps, that lag and that delay -- the delay in
seconds seen in events at the event's own period and sampling phase
(:func:`~afrjax.plant.sensor.event_delay`). The per-event models are one ``vmap`` of
:func:`~afrjax.observer.models.make_observer_model` (:func:`scheduled_model`); the filter
is the one ``lax.scan`` of :func:`~afrjax.observer.kalman.kalman_filter`, each event its own
phase index. An event's model applies that event's taps to the mixtures its reading sees
(``floor(d)`` to ``floor(d) + 2`` events back), where the plant mixed them with their own
events' taps: exact in a hold, a few events' lag of the taps in a ramp.

The fast path (``observer.steady_state=true``) tabulates the steady-state gains per grid
point (:func:`tabulated_gains`: each grid point's model at that point's speed and the log's
sampling phase, :func:`~afrjax.observer.steady_state.steady_state_gains` vmapped over the
grid) and blends them per event with the same bilinear weights as the parameters, each
first moved along the cyclic state to the event's delay (:func:`scheduled_gains`), while
the state prediction uses the event's own interpolated model. This is gain scheduling: the
gain is the exact steady-state gain at the grid points and in a hold there; between grid
points it is the blend of its neighbours' gains, not the steady-state gain of the
interpolated model, and during transients it ignores the covariance's own transient. The
full filter (the default) has neither approximation; the fast path needs one sampling
phase over the log (the gains are tabulated at it), and ``estimate`` warns where its fixed
gains settle slower than the log's windows of constant inputs
(:func:`~afrjax.observer.estimate.warn_fixed_gain_settling`).

With ``observer.model=known-input`` (what ``auto``, the default, runs with the full filter
and no gate) the same interpolated taps, lag and delay drive the known-input observer
(:func:`afrjax.observer.known_input_log.estimate_log_map_known_inputs`): each charge's
effect carries its cylinder's K interpolated at that event, so a load or speed change moves
every cylinder by what the map says, and the sensor corrects what it does not.

Outside the map the parameters are those of its edge (clamped), and :func:`warn_map_range`
says which range the log left.
"""
from __future__ import annotations

import warnings

import jax
import jax.numpy as jnp
import numpy as np

from .._export import exported_jit
from ..errors import AfrjaxError, AfrjaxWarning
from ..paramsmap import LOAD_KEYS, ParamsMap, corner_weights, interpolate, interpolate_values
from ..plant.airflow import event_period_s
from ..plant.event_model import make_params
from ..plant.sensor import event_delay
from .models import ObserverModel, make_observer_model
from .steady_state import SteadyStateGains, fixed_gain_settling_events, steady_state_gains


def cycle_mean(values, cylinder, n_cyl: int) -> np.ndarray:
    """Per event, the mean over the cylinders of each one's latest value (its current
    cycle; before a cylinder's first event its first value). **Arguments:** ``values``,
    ``cylinder`` (1-based): shape (n_events,). **Returns:** shape (n_events,)."""
    from .estimate import true_cylinder_afr  # the one owner of "latest value per cylinder, held"

    return np.nanmean(true_cylinder_afr(values, cylinder, n_cyl), axis=1)


def event_load(log, load_key: str) -> np.ndarray:
    """The load of every event of ``log`` in the unit of a map's ``load_key``.

    ``"ivo_duration_deg"``: the mean intake-valve open duration over the cylinders of the
    current cycle (:func:`cycle_mean`); ``"air_mg"``: the same of the log's ``air_mg``
    column (the ECU's air-charge estimate). **Returns:** shape (n_events,)."""
    if load_key not in LOAD_KEYS:
        raise AfrjaxError(f"map load {load_key!r} is not one of {', '.join(LOAD_KEYS)}")
    column = getattr(log, load_key, None)
    if column is None:
        raise AfrjaxError(f"{log.source}: the map's load is {load_key!r}, but the log has no {load_key} column")
    return cycle_mean(column, log.cylinder, log.n_cyl)


def warn_map_range(log, pmap: ParamsMap, speed_rpm, load, outside) -> str | None:
    """Warn (and say so) where the log leaves the map: its parameters there are clamped to
    the map's edge. **Returns:** the warning text, or ``None``."""
    outside = np.asarray(outside, bool)
    if not outside.any():
        return None
    s, ld = np.asarray(speed_rpm, float), np.asarray(load, float)
    r = pmap.ranges
    parts = []
    for name, x, (lo, hi) in (("speed_rpm", s, r["speed_rpm"]), (pmap.load_key, ld, r[pmap.load_key])):
        if x.min() < lo or x.max() > hi:
            parts.append(f"{name} {x.min():.6g}..{x.max():.6g} (map {lo:.6g}..{hi:.6g})")
    msg = (f"{log.source} runs outside its parameter map: {'; '.join(parts)}; {int(outside.sum())} of "
           f"{len(outside)} events use the parameters of the map's edge (clamped), an extrapolation")
    warnings.warn(msg, AfrjaxWarning, stacklevel=5)
    return msg


def _models(c, time_constant_s, delay_events, period_s, firing_order, kind, discretisation, q, r, q_sensor):
    """One :func:`make_observer_model` per row of the (vmapped) arguments."""
    n_cyl = len(firing_order)

    def build(c_k, T_k, d_k, ts_k):
        return make_observer_model(make_params(jnp.zeros(n_cyl, c_k.dtype), c_k, T_k, d_k), ts_k, firing_order,
                                   kind=kind, discretisation=discretisation, q=q, r=r, q_sensor=q_sensor)

    return jax.vmap(build)(c, time_constant_s, delay_events, period_s)


def scheduled_model(c, time_constant_s, delay_s, period_s, sample_phase_deg, firing_order, *,
                    kind: str = "augmented", discretisation: str = "zoh", q=1e-6, r=4e-4,
                    q_sensor=0.0) -> ObserverModel:
    """The observer model of every event from per-event parameters.

    **Arguments:** ``c``: shape (n_events, n_taps); ``time_constant_s``, ``delay_s`` [s],
    ``period_s`` (each event's period), ``sample_phase_deg``: shape (n_events,);
    ``firing_order``: static; ``kind``: ``"augmented"`` or ``"paper"``; the rest as
    :func:`~afrjax.observer.models.make_observer_model`. Traceable (jit, vmap).

    **Returns:** :class:`ObserverModel` with ``F`` shape (n_events, n_state, n_state) and
    ``H`` shape (n_events, n_state): event ``k``'s model is phase index ``k``.
    """
    fo = tuple(int(v) for v in firing_order)
    c = jnp.asarray(c)
    delay = event_delay(jnp.asarray(delay_s, c.dtype), jnp.asarray(period_s, c.dtype),
                        jnp.asarray(sample_phase_deg, c.dtype), n_cyl=len(fo))
    m = _models(c, jnp.asarray(time_constant_s, c.dtype), delay, jnp.asarray(period_s, c.dtype), fo, kind,
                discretisation, q, r, q_sensor)
    return ObserverModel(m.F[:, 0], m.H[:, 0], m.Q[0], m.R[0])


# one program, kept across processes (a fresh process traced it: about 0.15 s)
_scheduled_jit = exported_jit(scheduled_model, static_argnames=("firing_order", "kind", "discretisation"))


def grid_models(pmap: ParamsMap, sample_phase_deg: float, firing_order, *, kind: str = "augmented",
                discretisation: str = "zoh", q=1e-6, r=4e-4, q_sensor=0.0) -> ObserverModel:
    """Every grid point's observer model at that point's speed and the sampling phase
    ``sample_phase_deg``: ``F`` shape (n_speed * n_load, n_state, n_state), ``H`` shape
    (n_speed * n_load, n_state), the points speed-major."""
    fo = tuple(int(v) for v in firing_order)
    grid = pmap.stacked()
    n_s, n_l = pmap.shape
    period = np.broadcast_to(event_period_s(np.asarray(pmap.speed_rpm, float)[:, None], len(fo)), (n_s, n_l))
    flat = lambda x: jnp.asarray(np.reshape(x, (n_s * n_l,) + np.shape(x)[2:]), jnp.result_type(float))
    return _scheduled_jit(flat(grid.c), flat(grid.time_constant_s), flat(grid.delay_s), flat(period),
                          jnp.full(n_s * n_l, float(sample_phase_deg)), fo, kind=kind,
                          discretisation=discretisation, q=q, r=r, q_sensor=q_sensor)


def tabulated_gains(pmap: ParamsMap, sample_phase_deg: float, firing_order, *, kind: str = "augmented",
                    discretisation: str = "zoh", q=1e-6, r=4e-4, q_sensor=0.0,
                    model: ObserverModel | None = None) -> SteadyStateGains:
    """Steady-state gains of every grid point's model (at that point's speed and the sampling
    phase ``sample_phase_deg``; ``model``: :func:`grid_models`' answer, made here if not
    given). **Returns:** :class:`SteadyStateGains` with leading axes
    (n_speed, n_load) and no phase axis: ``gain`` (n_s, n_l, n_state), ``innovation_var``
    (n_s, n_l), ``cov`` (n_s, n_l, n_state, n_state), ``change`` (n_s, n_l)."""
    n_s, n_l = pmap.shape
    if model is None:
        model = grid_models(pmap, sample_phase_deg, firing_order, kind=kind, discretisation=discretisation,
                            q=q, r=r, q_sensor=q_sensor)
    one = jax.vmap(lambda F, H: steady_state_gains(ObserverModel(F[None], H[None], model.Q, model.R),
                                                   jnp.zeros(1, jnp.int32)))
    g = jax.jit(one)(model.F, model.H)
    shape = lambda x: np.reshape(np.asarray(x)[:, 0] if np.ndim(x) > 1 else np.asarray(x), (n_s, n_l) + np.shape(x)[2:])
    return SteadyStateGains(shape(g.gain), shape(g.innovation_var), shape(g.cov), np.reshape(np.asarray(g.change), (n_s, n_l)))


def sensor_rows(model: ObserverModel, n_cyl: int) -> np.ndarray:
    """The ``"augmented"`` models' sensor rows on the cylinder states, ``F[..., n_cyl, :n_cyl]``
    (the lag's drive: taps, delay and interpolation together), numpy, shape (..., n_cyl)."""
    return np.asarray(model.F)[..., n_cyl, :n_cyl]


def rotate_cylinder_states(x, shift, n_cyl: int, axes=(-1,)):
    """The cylinder states of a gain or covariance moved ``shift`` events along the cyclic
    state (axes ``axes``; the states after the ``n_cyl`` cylinder ones stay):
    ``K[s] -> K[(s - shift) mod n_cyl]``. For ``"augmented"`` that is the steady-state gain
    of the model whose sensor row is moved so (``shift`` more events of delay, or its taps
    rotated): the two models are similar through the cyclic shift of the state. numpy."""
    x = np.asarray(x)
    n = x.shape[axes[0]]
    idx = np.concatenate([(np.arange(n_cyl) - shift) % n_cyl, np.arange(n_cyl, n)])
    for ax in axes:
        x = np.take(x, idx, axis=ax)
    return x


def _best_shift(rows, corner_rows, n_cyl: int) -> np.ndarray:
    """Per event, the shift of the corner's sensor row (n, n_cyl) that lies closest to the
    event's (n, n_cyl): the largest inner product over the ``n_cyl`` cyclic shifts."""
    dots = np.stack([np.sum(rows * rotate_cylinder_states(corner_rows, r, n_cyl), axis=-1) for r in range(n_cyl)])
    return np.argmax(dots, axis=0)


def scheduled_gains(pmap: ParamsMap, table: SteadyStateGains, speed_rpm, load, *, event_rows=None,
                    table_rows=None, n_cyl: int | None = None) -> SteadyStateGains:
    """:func:`tabulated_gains` blended per event with the map's bilinear weights: one row
    per event (phase index ``k``), for :func:`~afrjax.observer.steady_state.steady_state_filter`.

    With ``event_rows`` (each event's sensor row, shape (n_events, n_cyl)), ``table_rows``
    (the grid points', shape (n_speed, n_load, n_cyl); :func:`sensor_rows`) and ``n_cyl`` (the
    ``"augmented"`` model), each corner's gain and covariance are first moved along the
    cyclic state by the shift that brings its sensor row closest to the event's
    (:func:`rotate_cylinder_states`): the gain of a model whose delay is one event longer is
    the same gain moved one cylinder state on. Blended as they are, two grid points whose
    delays differ by about an event (or whose taps were rotated) give gains that point at
    different cylinders. At a grid point (its own row) nothing moves. Without them (the
    ``"paper"`` model: no delay) the gains are blended as they are."""
    if event_rows is None:
        (gain, S, cov), _ = interpolate_values(pmap, (table.gain, table.innovation_var, table.cov), speed_rpm, load)
    else:
        corners, weights, _ = corner_weights(pmap, speed_rpm, load)
        rows, grid_rows = np.asarray(event_rows, float), np.asarray(table_rows, float)
        moved_gain = np.stack([rotate_cylinder_states(table.gain, r, n_cyl) for r in range(n_cyl)])
        moved_cov = np.stack([rotate_cylinder_states(table.cov, r, n_cyl, axes=(-2, -1)) for r in range(n_cyl)])
        S_table = np.asarray(table.innovation_var)
        gain, S, cov = 0.0, 0.0, 0.0
        for (ci, cj), w in zip(corners, weights):
            r = _best_shift(rows, grid_rows[ci, cj], n_cyl)
            gain = gain + w[:, None] * moved_gain[r, ci, cj]
            cov = cov + w[:, None, None] * moved_cov[r, ci, cj]
            S = S + w * S_table[ci, cj]
    dtype = jnp.result_type(float)
    return SteadyStateGains(jnp.asarray(gain, dtype), jnp.asarray(S, dtype), jnp.asarray(cov, dtype),
                            jnp.asarray(np.max(table.change), dtype))


def event_schedule(log, pmap: ParamsMap, *, warn: bool = True):
    """The map at every event of ``log``: ``(interpolated, speed_rpm, load)``
    (:func:`afrjax.paramsmap.interpolate` at the log's speed and :func:`event_load`), with
    :func:`warn_map_range` where it leaves the map."""
    speed = np.asarray(log.speed_rpm, dtype=float)
    load = event_load(log, pmap.load_key)
    interp = interpolate(pmap, speed, load)
    if warn:
        warn_map_range(log, pmap, speed, load, interp.outside)
    return interp, speed, load


def estimate_log_map(log, pmap: ParamsMap, ocfg, *, warn: bool = True):
    """:func:`~afrjax.observer.estimate.estimate_log` with a map: the scheduled observer.

    Observer models ``"augmented"`` and ``"paper"`` (where the inputs step, ``ocfg.q_step``
    as in the single-point observer, at each event's own delay) and ``"known-input"``
    (:func:`afrjax.observer.known_input_log.estimate_log_map_known_inputs`; what ``"auto"``
    runs with the full filter and no gate), one reading per event.
    **Returns:** :class:`~afrjax.observer.estimate.Estimate` (``model``: the per-event
    models; ``observability``: that of the event whose pattern margin is smallest).
    """
    from .estimate import (Estimate, _event_models_jit, _filter_jit, _fixed_gain_jit, check_known_input,
                           check_sensor_samples, cylinder_estimates, log_step_variance, mass_mixture_taps,
                           observer_kind, warn_fixed_gain_settling, warn_mean_afr, warn_mixing_approximation,
                           warn_outliers)
    from .kalman import initial_state
    from .models import check_model, n_cyl_of
    from .observability import check_observability, sampling_phase_warning, whole_delay_events

    if log.samples_per_event > 1:
        raise AfrjaxError(f"{log.source}: a parameter map takes one reading per event; this log has "
                          f"{log.samples_per_event}")
    observer = observer_kind(ocfg, log, pmap)
    if observer == "known-input":
        check_known_input(ocfg, log)
    kind = check_model("augmented" if observer == "known-input" else observer)  # the report's models
    if kind not in ("augmented", "paper"):
        raise AfrjaxError(f"observer.model={ocfg.model} does not take a parameter map (its points have no "
                          f"per-phase taps to interpolate); use observer.model=augmented or known-input")
    discs = {p.discretisation for row in pmap.points for p in row}
    if len(discs) > 1:
        raise AfrjaxError(f"the map's points mix discretisations ({', '.join(sorted(discs))})")
    disc = discs.pop()
    fo = tuple(int(v) for v in log.firing_order)
    n_cyl = len(fo)
    check_sensor_samples(log, n_cyl, ocfg.init_samples, warn=warn)
    interp, speed, load = event_schedule(log, pmap, warn=warn)
    pe = interp.params
    dtype = jnp.result_type(float)
    period = event_period_s(speed, n_cyl)
    phase_deg = np.asarray(log.phase_deg(), dtype=float)
    model = _scheduled_jit(jnp.asarray(pe.c, dtype), jnp.asarray(pe.time_constant_s, dtype),
                           jnp.asarray(pe.delay_s, dtype), jnp.asarray(period, dtype), jnp.asarray(phase_deg, dtype),
                           fo, kind=kind, discretisation=disc, q=ocfg.q, r=ocfg.r, q_sensor=ocfg.q_sensor)
    delay = np.asarray(event_delay(pe.delay_s, period, phase_deg, n_cyl=n_cyl))  # per event, as the samples see it
    margins = event_margins(pe, period, delay, n_cyl, disc)
    worst = int(np.argmin(margins))
    if warn:  # each event's sampling instant against the one that makes its seen delay whole
        whole = event_margins(pe, period, whole_delay_events(delay), n_cyl, disc)
        msg = sampling_phase_warning(margins, whole, delay, phase_deg, np.asarray(pe.delay_s), n_cyl=n_cyl,
                                     source=log.source)
        if msg:
            warnings.warn(msg, AfrjaxWarning, stacklevel=2)
    report = check_observability(ObserverModel(model.F[worst:worst + 1], model.H[worst:worst + 1], model.Q, model.R),
                                 fo, n_cyl_of(model, kind), first_cylinder=int(log.cylinder[0]), warn=warn,
                                 label=f"scheduled observer model {kind!r} ({disc}) at event {worst}")
    if observer == "known-input":
        from .known_input_log import estimate_log_map_known_inputs

        return estimate_log_map_known_inputs(log, pmap, ocfg, interp, period, load, delay, model, report,
                                             warn=warn)
    cylinder = jnp.asarray(log.cylinder - 1, jnp.int32)
    y = jnp.asarray(log.afr_sensor, dtype)
    phase = jnp.arange(log.n_events, dtype=jnp.int32)
    mixture = mass_mixture_taps(log, pmap.central(), delay, kind, c_event=np.asarray(pe.c, float),
                                K_event=np.asarray(pe.K, float))
    if ocfg.steady_state and warn:
        warn_mixing_approximation(log, mixture, "observer.steady_state=true (tabulated gains)")
    if mixture.taps is not None and not ocfg.steady_state:
        # mixing by mass, the cylinders' fuel different: each event's mixtures with their own taps
        model = _event_models_jit(jnp.asarray(mixture.taps, dtype), jnp.asarray(pe.time_constant_s, dtype),
                                  jnp.asarray(delay, dtype), jnp.asarray(period, dtype), n_cyl=n_cyl, kind=kind,
                                  discretisation=disc, q=ocfg.q, r=ocfg.r, q_sensor=ocfg.q_sensor)
    init = initial_state(model, y, n_cyl_of(model, kind), n_samples=ocfg.init_samples, p0=ocfg.p0)
    settling = None
    if ocfg.steady_state:
        if not np.all(phase_deg == phase_deg[0]):
            raise AfrjaxError(f"{log.source}: observer.steady_state=true with a map needs one sampling phase over "
                              f"the log (the gains are tabulated at it); use the full filter")
        grid = grid_models(pmap, float(phase_deg[0]), fo, kind=kind, discretisation=disc, q=ocfg.q, r=ocfg.r,
                           q_sensor=ocfg.q_sensor)
        table = tabulated_gains(pmap, float(phase_deg[0]), fo, model=grid)
        aligned = dict(event_rows=sensor_rows(model, n_cyl), n_cyl=n_cyl,
                       table_rows=sensor_rows(grid, n_cyl).reshape(pmap.shape + (n_cyl,))) if kind == "augmented" else {}
        gains = scheduled_gains(pmap, table, speed, load, **aligned)
        result = _fixed_gain_jit(model, gains, y, phase, init.mean, gate_chi2=ocfg.gate_chi2,
                                 gate_reset_events=ocfg.gate_reset_events, gate_window=n_cyl)
        if warn:  # each window's closed loop: its last event's model and blended gain
            F, H, K = np.asarray(model.F), np.asarray(model.H), np.asarray(gains.gain)
            settling = warn_fixed_gain_settling(
                log, lambda stop: fixed_gain_settling_events(F[stop - 1][None], H[stop - 1][None], K[stop - 1][None]),
                n_cyl)
    else:
        q_event = log_step_variance(log, delay, model.F.shape[-1], ocfg.q_step, ocfg.common_steps)
        result = _filter_jit(model, y, phase, init, q_event=jnp.asarray(q_event, dtype), gate_chi2=ocfg.gate_chi2,
                             gate_reset_events=ocfg.gate_reset_events, gate_window=n_cyl, cov="diag")
    est, exhausting = cylinder_estimates(result.mean, cylinder, fo)
    if warn:
        if settling is None:  # (fixed gains that lag the steps: their innovations are no outliers)
            warn_outliers(result, log, n_cyl, ocfg.gate_chi2, pmap)
        warn_mean_afr(log, pmap.central().event_model_params()._replace(K=jnp.asarray(pe.K, dtype)))
    return Estimate(np.asarray(est), np.asarray(exhausting), result, model, report, kind)


def log_pattern_margin_map(log, pmap: ParamsMap) -> float:
    """:func:`~afrjax.observer.observability.log_pattern_margin` with a map: the smallest
    pattern margin over the log's events, each with its interpolated parameters."""
    interp, speed, _ = event_schedule(log, pmap, warn=False)
    period = event_period_s(speed, log.n_cyl)
    delay = event_delay(interp.params.delay_s, period, log.phase_deg(), n_cyl=log.n_cyl)
    return float(np.min(event_margins(interp.params, period, delay, log.n_cyl, pmap.central().discretisation)))


def _event_margins(c, time_constant_s, delay_events, period_s, *, n_cyl: int, discretisation: str):
    from .observability import pattern_margin

    return jax.vmap(lambda c, T, d, ts: pattern_margin(c, T, d, ts, n_cyl=n_cyl, discretisation=discretisation))(
        c, time_constant_s, delay_events, period_s)


_event_margins_jit = exported_jit(_event_margins, static_argnames=("n_cyl", "discretisation"))

#: :func:`event_margins` pads a log's events to a power of two (at least this many), so
#: that logs of different lengths share one compiled program
MARGIN_BLOCK_EVENTS = 1024


def event_margins(per_event, period_s, delay_events, n_cyl: int, discretisation: str) -> np.ndarray:
    """:func:`~afrjax.observer.observability.pattern_margin` of every event's parameters
    (``per_event``: :class:`~afrjax.paramsmap.MapArrays` per event). Shape (n_events,).

    One compiled program (until 2026-12-24 a ``vmap`` run op by op: 0.7 s a call on a
    2,800-event drive cycle, and a map's ``estimate`` made three of them)."""
    args = [np.asarray(x, float) for x in (per_event.c, per_event.time_constant_s, delay_events, period_s)]
    n = len(args[2])
    size = max(MARGIN_BLOCK_EVENTS, 1 << max(n - 1, 0).bit_length())
    padded = [np.pad(a, [(0, size - n)] + [(0, 0)] * (a.ndim - 1), mode="edge") for a in args]
    dtype = jnp.result_type(float)
    out = _event_margins_jit(*(jnp.asarray(a, dtype) for a in padded), n_cyl=n_cyl, discretisation=discretisation)
    return np.asarray(out)[:n]
