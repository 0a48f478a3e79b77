"""Cylinder A/F estimates from an event log: filter, map to cylinder numbers, score.

- :func:`cylinder_estimates` maps the filter's cyclic state back to cylinder numbers via
  the firing order.
- :func:`estimate_log` runs the observer of :class:`ObserverSettings` on an
  :class:`~afrjax.data.eventlog.EventLog` with identified parameters (what
  ``afrjax estimate`` does).
- :func:`constant_segments`, :func:`steady_state_mask`, :func:`true_cylinder_afr` and
  :func:`estimation_errors` define the scores, so the README's numbers can be reproduced:

  *steady-state error* = the largest relative error ``|est - true| / true`` of any
  cylinder's estimate over the **last half of every constant-input segment**. A segment
  starts with the cycle (``n_cyl`` events, counted from event 0) in which a cylinder's
  inputs (``ivo_duration_deg``, ``fuel_mg``, ``speed_rpm``) first differ from its previous
  cycle's, or where ``set`` changes; a negative ``set`` marks a transition (the
  ``drive-cycle``'s ramps), whose segments are not steady (:func:`steady_segments`). ``true`` is the per-event true A/F of each cylinder:
  ``afr_cylinder`` of its latest exhaust event (held between its events). The
  *settling time* of a segment is the number of cycles from its start after which that
  error stays below ``settle_tol`` until the segment ends.

  Where the true A/F scatters from cycle to cycle (the reference engine), no observer can
  follow the per-event truth; ``steady_max_vs_mean`` scores the estimates against each
  cylinder's mean true A/F over each steady-state window instead.
"""
from __future__ import annotations

import math
import warnings
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from .._export import exported_jit
from ..errors import AfrjaxError, AfrjaxWarning, check_choice
from ..plant.airflow import event_period_s
from ..plant.event_model import cylinder_afr, mixing_fuel_mg
from .kalman import FilterResult, initial_state, kalman_filter
from ..plant.firing_order import FiringOrder
from .models import (ObserverModel, check_model, event_mixture_taps, event_observer_models,
                     make_observer_model, n_cyl_of, phase_index)
from .observability import ObservabilityReport, check_observability, warn_sampling_phase
from .steady_state import fixed_gain_settling_events, steady_state_filter, steady_state_gains


def cylinder_estimates(mean, cylinder, firing_order):
    """Each cylinder's current A/F estimate at every event, in cylinder-number order.

    **Arguments:** ``mean``: shape (..., n_events, n_state), filtered means (the first
    ``n_cyl`` states are ``L(k), L(k-1), ...``); ``cylinder``: shape (n_events,), int,
    0-based exhausting cylinder; ``firing_order``: static cylinder numbers.

    **Returns:** ``(afr_est, afr_exhausting)``: shapes (..., n_events, n_cyl) with column
    ``i`` for cylinder ``i+1``, and (..., n_events), the exhausting cylinder's estimate.
    """
    pos = jnp.asarray(FiringOrder.of(firing_order).phase_of_cylinder)
    n_cyl = pos.shape[0]
    cylinder = jnp.asarray(cylinder)
    # state index of cylinder c at event k: (pos[cyl(k)] - pos[c]) mod n_cyl
    j = (pos[cylinder][:, None] - pos[None, :]) % n_cyl  # (n_events, n_cyl)
    mean = jnp.asarray(mean)
    j = jnp.broadcast_to(j, mean.shape[:-1] + (n_cyl,))
    est = jnp.take_along_axis(mean[..., :n_cyl], j, axis=-1)
    return est, mean[..., 0]


_cylinder_estimates_jit = exported_jit(cylinder_estimates, static_argnames=("firing_order",))


class Estimate(NamedTuple):
    """Result of :func:`estimate_log` (numpy).

    **Fields:** ``afr_est``: shape (n_events, n_cyl), cylinder-number order;
    ``afr_cylinder_est``: shape (n_events,), the exhausting cylinder's estimate;
    ``result``: the :class:`~afrjax.observer.kalman.FilterResult`; ``model``: the
    :class:`~afrjax.observer.models.ObserverModel`; ``observability``:
    :class:`~afrjax.observer.observability.ObservabilityReport`; ``observer``: the observer
    that ran (``observer.model=auto`` resolved, :func:`observer_kind`).
    """

    afr_est: np.ndarray
    afr_cylinder_est: np.ndarray
    result: FilterResult
    model: ObserverModel
    observability: ObservabilityReport
    observer: str = "augmented"


def observer_kind(ocfg, log, params=None) -> str:
    """The observer ``ocfg.model`` runs on ``log`` with ``params`` (an
    :class:`~afrjax.paramsfile.IdentifiedParams` or a :class:`~afrjax.paramsmap.ParamsMap`).

    ``"auto"`` (the default) is ``"known-input"`` (the identified model predicts each charge
    from the logged commands, the sensor corrects: :mod:`afrjax.observer.known_input_log`)
    where that observer applies and was measured to help: one reading per event, the full
    filter (``steady_state=false``) and the gate off, with one point's parameters or a map
    (the scheduled known-input observer), on the EMVT air path (valve durations) and on the
    conventional air path (``air_mg``) with parameters that mix by mass (there the model's
    A/F mixing against the engine's mass mixing had made known-input worse on the drive
    cycle, README, *Observers*). Otherwise ``"augmented"``: several readings per event, fixed
    gains, a gate, a charge log with parameters that mix by A/F. Any other value is
    returned as it is.
    """
    if ocfg.model != "auto":
        return ocfg.model
    point = params.central() if hasattr(params, "central") else params
    by_mass = point is not None and point.mixing == "mass"
    if not _known_input_ignores(ocfg, log) and (log.air_path == "emvt" or by_mass):
        return "known-input"
    return "augmented"


def _known_input_ignores(ocfg, log) -> list[str]:
    """What of ``ocfg`` and ``log`` the known-input observer would ignore (it runs the full
    filter on one reading per event without a gate): fixed gains, a gate, several readings
    per event; each named for a message. Empty where it applies."""
    return [what for what, on in (("observer.steady_state=true", ocfg.steady_state),
                                  (f"observer.gate_chi2={ocfg.gate_chi2:g} (a gate)", ocfg.gate_chi2 > 0),
                                  (f"{log.samples_per_event} readings per event", log.samples_per_event > 1)) if on]


def check_known_input(ocfg, log) -> None:
    """Refuse what the known-input observer does not do, where it was asked for by name
    (:func:`_known_input_ignores`; ``auto`` runs ``augmented`` there, :func:`observer_kind`).
    Raises :class:`~afrjax.errors.AfrjaxError` naming the setting."""
    asked = _known_input_ignores(ocfg, log)
    if asked:
        raise AfrjaxError(f"{log.source}: observer.model=known-input runs the full filter on one reading per "
                          f"event without a gate, so {' and '.join(asked)} would be ignored; use "
                          f"observer.model=augmented (or auto, which picks it)")


def _constant(x) -> bool:
    x = np.asarray(x, dtype=float)
    return bool(np.all(np.abs(x - x[0]) <= 1e-9 * np.abs(x[0])))


# one program each (a warm process reads them back untraced, :mod:`afrjax._export`): op by
# op, building the model and its first state cost about a hundred tiny programs
_filter_jit = exported_jit(kalman_filter, static_argnames=("cov", "unroll"))
_model_jit = exported_jit(make_observer_model, static_argnames=("firing_order", "kind", "discretisation"))
_init_jit = exported_jit(initial_state, static_argnames=("n_cyl", "n_samples"))
_event_models_jit = exported_jit(event_observer_models, static_argnames=("n_cyl", "kind", "discretisation"))
_cylinder_afr_jit = exported_jit(cylinder_afr)


# the fixed-gain path in two programs, the gains apart: the settling warning reads them, and a
# map's fast path runs the same filter with its own (blended) gains
_gains_jit = exported_jit(steady_state_gains, static_argnames=("n_events",))
_fixed_gain_jit = exported_jit(steady_state_filter, static_argnames=("gate_window", "unroll"))


class ObserverSettings(NamedTuple):
    """Settings of :func:`estimate_log` (variances in (A/F)^2; the meaning of each field is
    that of :class:`afrjax.config.ObserverConfig`, read by
    :func:`afrjax.workflows.models.observer_settings_from_config`).

    **Fields:** ``model`` (``"auto"``, ``"augmented"``, ``"paper"``, ``"periodic"`` or
    ``"known-input"``; :func:`observer_kind`), ``q``,
    ``q_step``, ``r``, ``q_sensor``, ``p0``, ``init_samples``, ``gate_chi2``,
    ``gate_reset_events``, ``steady_state``, ``common_steps``.
    """

    model: str
    q: float
    q_step: float
    r: float
    q_sensor: float
    p0: float
    init_samples: int
    gate_chi2: float
    gate_reset_events: int
    steady_state: bool
    common_steps: str = "common"


def estimate_log(log, params, ocfg: ObserverSettings, *, warn: bool = True) -> Estimate:
    """Run the observer of ``ocfg`` over a log.

    **Arguments:** ``log``: :class:`~afrjax.data.eventlog.EventLog`; ``params``:
    :class:`~afrjax.paramsfile.IdentifiedParams` (``c``, ``time_constant_s``,
    ``delay_events``, ``discretisation``, and ``c_phase`` for ``"periodic"``);
    ``ocfg``: :class:`ObserverSettings`;
    ``warn``: warn if the model is not observable.

    The model is built for the log's speed and sampling phase (its ``sample_phase_deg``
    column); if either varies, one model per event: the lag's coefficients follow the event
    period, the delay in events is the physical ``delay_s`` at that period less the phase
    (:meth:`~afrjax.paramsfile.IdentifiedParams.delay_events_at`). Where a cylinder's inputs
    (valve duration, fuel; not speed: :func:`input_steps`) differ from its previous cycle's,
    its state gets the extra variance ``ocfg.q_step`` once the readings see the change
    (:func:`step_variance`; the log says *when* its A/F may jump, not by how much). With
    ``ocfg.steady_state`` the fixed gains of :func:`~afrjax.observer.steady_state.steady_state_gains`
    are used: no ``q_step`` and no covariance inflation at gate resets (for long logs at
    steady conditions).

    With a :class:`~afrjax.paramsmap.ParamsMap` for ``params``: the scheduled observer
    (:func:`afrjax.observer.scheduled.estimate_log_map`), the parameters interpolated per
    event at its speed and load.

    **Returns:** :class:`Estimate`.
    """
    from ..paramsmap import ParamsMap

    if isinstance(params, ParamsMap):
        from .scheduled import estimate_log_map

        check_air_path(log, params.central())
        if warn:
            warn_params_fit(log, params)
        return estimate_log_map(log, params, ocfg, warn=warn)
    check_air_path(log, params)
    if warn:
        warn_params_fit(log, params)
        warn_operating_range(log, params)
        warn_sampling_phase(log, params)
    kind = observer_kind(ocfg, log, params)
    if kind == "known-input":
        from .known_input_log import estimate_log_known_inputs

        check_known_input(ocfg, log)
        return estimate_log_known_inputs(log, params, ocfg, warn=warn)
    kind = check_model(kind)
    fo = tuple(log.firing_order)
    n_cyl = len(fo)
    check_sensor_samples(log, n_cyl, ocfg.init_samples, warn=warn)
    dtype = jnp.result_type(float)
    ep = params.event_model_params()
    c_phase = None
    if kind == "periodic" and params.c_phase is not None:
        c_phase = jnp.asarray(params.c_phase, dtype)
    elif kind == "periodic" and warn:
        warnings.warn("observer.model=periodic, but the parameters have no c_phase: every "
                      "exhaust phase uses c (the augmented model)", AfrjaxWarning, stacklevel=2)
    build = lambda period, delay: _model_jit(
        ep._replace(delay_events=delay), period, fo, kind=kind, discretisation=params.discretisation,
        q=ocfg.q, r=ocfg.r, q_sensor=ocfg.q_sensor, c_phase=c_phase)
    cylinder = jnp.asarray(log.cylinder - 1, jnp.int32)
    y = jnp.asarray(log.afr_sensor, dtype)
    period_s = event_period_s(log.speed_rpm, n_cyl)  # per event
    delay = params.delay_events_at(period_s, log.phase_deg())  # per event, as the samples see it
    mean_period = float(event_period_s(np.mean(log.speed_rpm), n_cyl))
    model = build(mean_period, float(params.delay_events_at(mean_period, float(np.mean(log.phase_deg())))))
    label = f"observer model {kind!r} ({params.discretisation})" if kind != "paper" else "observer model 'paper'"
    report = check_observability(model, fo, n_cyl_of(model, kind),
                                 first_cylinder=int(log.cylinder[0]), warn=warn and log.samples_per_event == 1,
                                 label=label)
    if log.samples_per_event > 1:
        return _estimate_multirate(log, params, ocfg, ep, kind, report, warn)
    mixture = mass_mixture_taps(log, params, delay, kind)
    if ocfg.steady_state and warn:
        warn_mixing_approximation(log, mixture, "observer.steady_state=true (one model, fixed gains)")
    if mixture.taps is not None and not ocfg.steady_state:
        # mixing by mass, the cylinders' fuel different: each event's mixtures with their own taps
        run_model = _event_models_jit(jnp.asarray(mixture.taps, dtype),
                                      jnp.full(log.n_events, params.time_constant_s, dtype),
                                      jnp.asarray(delay, dtype), jnp.asarray(period_s, dtype), n_cyl=n_cyl,
                                      kind=kind, discretisation=params.discretisation, q=ocfg.q, r=ocfg.r,
                                      q_sensor=ocfg.q_sensor)
        phase = jnp.arange(log.n_events, dtype=jnp.int32)
    elif _constant(log.speed_rpm) and _constant(log.phase_deg()):
        phase = phase_index(model, cylinder)
        run_model = model
    else:
        if ocfg.steady_state:
            raise AfrjaxError("observer.steady_state=true needs a log at one constant speed and sampling phase")
        per_event = jax.vmap(build)(jnp.asarray(period_s, dtype), jnp.asarray(delay, dtype))
        k = jnp.arange(log.n_events)
        ph = phase_index(model, cylinder)
        run_model = ObserverModel(per_event.F[k, ph], per_event.H[k, ph], model.Q, model.R)
        phase = k.astype(jnp.int32)
    init = _init_jit(run_model, y, n_cyl_of(model, kind), n_samples=ocfg.init_samples, p0=ocfg.p0)
    settling = None
    if ocfg.steady_state:
        cycle_phase = phase_index(model, jnp.asarray(
            FiringOrder.of(fo).starting_at(int(log.cylinder[0])).cylinder_of_phase))
        cycle_phase = cycle_phase if model.F.shape[0] > 1 else cycle_phase[:1]
        gains = _gains_jit(run_model, cycle_phase)
        result = _fixed_gain_jit(run_model, gains, y, phase, init.mean, gate_chi2=ocfg.gate_chi2,
                                 gate_reset_events=ocfg.gate_reset_events, gate_window=n_cyl)
        if warn:
            ph = np.asarray(cycle_phase)
            settling = warn_fixed_gain_settling(log, fixed_gain_settling_events(
                np.asarray(run_model.F)[ph], np.asarray(run_model.H)[ph], np.asarray(gains.gain)[ph]), n_cyl)
    else:
        q_event = log_step_variance(log, delay, run_model.F.shape[-1], ocfg.q_step, ocfg.common_steps)
        result = _filter_jit(run_model, y, phase, init, q_event=jnp.asarray(q_event, dtype),
                             gate_chi2=ocfg.gate_chi2,
                             gate_reset_events=ocfg.gate_reset_events, gate_window=n_cyl,
                             cov="diag")
    est, exhausting = _cylinder_estimates_jit(result.mean, cylinder, fo)
    if warn:
        if settling is None:  # (fixed gains that lag the steps: their innovations are no outliers)
            warn_outliers(result, log, n_cyl, ocfg.gate_chi2, params)
        warn_mean_afr(log, ep)
    return Estimate(np.asarray(est), np.asarray(exhausting), result, run_model, report, kind)


class MixtureTaps(NamedTuple):
    """:func:`mass_mixture_taps`: ``taps`` shape (n_events, n_back, n_taps), or ``None``
    where mixing by mass is mixing by the taps on this log; ``difference``: the largest
    difference of a pulse's weight between the two (0 where the parameters mix by A/F)."""

    taps: np.ndarray | None
    difference: float


def mass_mixture_taps(log, params, delay_events, kind: str, c_event=None, K_event=None) -> MixtureTaps:
    """The taps of every event's mixtures where the parameters mix by mass and the log's
    fuel makes that differ from their taps (the cylinders' fuel differs within a mixing
    window; :func:`~afrjax.observer.models.event_mixture_taps`).

    **Arguments:** ``delay_events``: the delay each event's reading sees, shape (n_events,)
    or scalar; ``kind``: the observer model (``"periodic"`` takes ``c_phase`` per exhausting
    cylinder); ``c_event``: shape (n_events, n_taps), taps per event (a map's), else the
    parameters'; ``K_event``: shape (n_events, n_cyl), K per event (a map's), else the
    parameters' (used where K is on the fuel, ``params.deviation``). **Returns:**
    :class:`MixtureTaps`."""
    if params.mixing != "mass":
        return MixtureTaps(None, 0.0)
    n_back = int(np.ceil(np.max(np.asarray(delay_events, dtype=float)))) + 3
    if c_event is None:
        c_event = np.asarray(params.c, dtype=float)
        if kind == "periodic" and params.c_phase is not None:
            c_event = np.asarray(params.c_phase, dtype=float)[np.asarray(log.cylinder) - 1]
    K = np.asarray(params.K if K_event is None else K_event, dtype=float)
    fuel = mixing_fuel_mg(K, np.asarray(log.cylinder) - 1, np.asarray(log.fuel_mg, dtype=float), params.deviation)
    taps = event_mixture_taps(c_event, fuel, log.n_cyl, n_back, mixing="mass")
    difference = float(np.max(np.abs(taps - event_mixture_taps(c_event, fuel, log.n_cyl, n_back, mixing="afr"))))
    return MixtureTaps(taps if difference > 1e-12 else None, difference)


#: the largest difference of a pulse's weight in a mixture between mixing by mass and by
#: A/F that an observer mixing by A/F runs without a warning
MIXING_WARN_TOL = 0.01


def warn_mixing_approximation(log, mixture: MixtureTaps, who: str) -> str | None:
    """Warn where an observer that mixes by A/F (``who``) runs on a log where mixing by mass
    weighs the pulses by more than :data:`MIXING_WARN_TOL` otherwise. **Returns:** the
    text, or ``None``."""
    if mixture.difference <= MIXING_WARN_TOL:
        return None
    msg = (f"{log.source}: the cylinders' fuel differs and the parameters mix by mass, but {who} mixes by "
           f"A/F: the pulses' weights differ by up to {mixture.difference:.3f} (an error of first order in "
           f"the fuel spread); observer.model=augmented with the full filter runs the model mixing by mass")
    warnings.warn(msg, AfrjaxWarning, stacklevel=3)
    return msg


def _estimate_multirate(log, params, ocfg: ObserverSettings, ep, kind: str, report, warn: bool) -> Estimate:
    """:func:`estimate_log` for a log with several readings per event
    (:mod:`afrjax.observer.multirate`)."""
    from .multirate import last_reading_means, make_multirate_model, multirate_inputs

    if kind != "augmented" or ocfg.steady_state:
        raise AfrjaxError(f"{log.source}: several readings per event need observer.model=augmented "
                          f"and observer.steady_state=false")
    fo = tuple(log.firing_order)
    n_cyl = len(fo)
    dtype = jnp.result_type(float)
    y, phase, q_steps, seen = multirate_inputs(log, params, q=ocfg.q, q_sensor=ocfg.q_sensor, q_step=ocfg.q_step,
                                               common_steps=ocfg.common_steps)
    m = len(seen)
    period = float(event_period_s(log.speed_rpm[0], n_cyl))
    model = make_multirate_model(ep, period, fo, seen, discretisation=params.discretisation, r=ocfg.r)
    yj = jnp.asarray(y, dtype)
    init = initial_state(model, yj, n_cyl, n_samples=ocfg.init_samples, p0=ocfg.p0)
    result = _filter_jit(model, yj, jnp.asarray(phase), init, q_event=jnp.asarray(q_steps, dtype),
                         gate_chi2=ocfg.gate_chi2, gate_reset_events=ocfg.gate_reset_events,
                         gate_window=n_cyl * m, cov="diag")
    cylinder = jnp.asarray(log.cylinder - 1, jnp.int32)
    est, exhausting = cylinder_estimates(last_reading_means(result.mean, m), cylinder, fo)
    if warn:
        warn_mean_afr(log, ep)
    return Estimate(np.asarray(est), np.asarray(exhausting), result, model, report, kind)


#: the model's stated accuracy of the mean A/F (air-flow fit and K): a logged mean farther
#: than this from the model's is warned about (a sensor offset, a wrong fuel or air path)
MEAN_AFR_TOLERANCE = 0.01


def check_sensor_samples(log, n_cyl: int, init_samples: int, *, warn: bool = True) -> None:
    """Refuse a log with too few valid sensor samples for the observer to converge
    (``init_samples`` plus four cycles); warn where a gap of more than two cycles leaves
    the estimates to the model's prediction alone."""
    valid = np.isfinite(np.asarray(log.afr_sensor, dtype=float))
    need = init_samples + 4 * n_cyl
    if valid.sum() < need:
        raise AfrjaxError(f"{log.source}: {int(valid.sum())} valid sensor samples in {log.n_events} events; "
                          f"the observer needs at least {need} (observer.init_samples + 4 cycles)")
    edges = np.flatnonzero(np.diff(np.r_[1, valid.astype(np.int8), 1]))  # starts and ends of gaps
    gaps = [(int(a), int(b)) for a, b in zip(edges[::2], edges[1::2]) if b - a > 2 * n_cyl]
    if warn and gaps:
        a, b = max(gaps, key=lambda g: g[1] - g[0])
        warnings.warn(f"{log.source}: {len(gaps)} gap(s) of missing sensor samples longer than two cycles, "
                      f"the longest events {a}..{b - 1}: the estimates there are the model's prediction, "
                      f"not measured", AfrjaxWarning, stacklevel=3)


def warn_outliers(result, log, n_cyl: int, gate_chi2: float, params=None) -> None:
    """With the gate off, warn when innovations beyond 4 sigma and 1 % of the reading (away
    from input steps and the first cycles) show outliers such as sensor spikes; not where
    ``params`` (the estimate's, one point or a map) fail the fit check
    (:func:`params_fit_failures`): a model that does not describe the engine mispredicts
    good samples, and the gate would reject them."""
    if gate_chi2 > 0 or (params is not None and params_fit_failures(log, params)[0]):
        return
    nu = np.asarray(result.innovation)
    chi2 = np.where(np.abs(nu) > 0.01 * np.abs(np.asarray(log.afr_sensor)), nu ** 2, 0.0) / np.asarray(
        result.innovation_var)
    steps = log_input_steps(log).astype(int)
    quiet = np.convolve(steps, np.ones(3 * n_cyl, int))[:log.n_events] == 0  # 3 cycles after a step
    quiet[:3 * n_cyl] = False
    n_out = int(np.sum((chi2 > 16.0) & quiet))
    if n_out > max(3, 1e-3 * quiet.sum()):
        warnings.warn(f"{log.source}: {n_out} sensor samples lie beyond 4 sigma of the observer's prediction "
                      f"(spikes or dropouts?); set observer.gate_chi2=16 to reject them", AfrjaxWarning,
                      stacklevel=3)


def warn_fixed_gain_settling(log, settling_events, n_cyl: int) -> str | None:
    """With fixed gains (``observer.steady_state=true``), warn where they take longer to
    settle than the log's windows of constant inputs last.

    Fixed gains are the covariance's end state: they neither start from the initial
    covariance nor take ``observer.q_step`` at an input step, so after the log's start and
    after every step the estimate moves only at the closed loop's own pace
    (:func:`~afrjax.observer.steady_state.fixed_gain_settling_events`; about 840 cycles at
    the paper's operating point). On the default ``ivct-steps`` log (60-cycle windows) that
    left the estimates 14.9 % off where the full filter was 0.37 % (measured 2026-12-24), and
    the only warning named outliers.

    **Arguments:** ``settling_events``: a number [events], or ``f(stop)`` giving the
    settling of the closed loop that runs at event ``stop - 1`` (a scheduled observer's
    model and gain change with the operating point). **Returns:** the message, or None
    where every window (the steady ones, :func:`steady_segments`) is long enough."""
    segments = steady_segments(log) or log_constant_segments(log)
    settle_of = settling_events if callable(settling_events) else (lambda stop: settling_events)
    lengths = np.asarray([b - a for a, b in segments], float)
    settles = np.asarray([settle_of(b) for _, b in segments], float)
    short = lengths < settles
    if not np.any(short):
        return None
    slowest = float(np.max(settles[short]))
    pace = (f"about {slowest / n_cyl:.0f} cycles" if math.isfinite(slowest)
            else "never (a mode of their closed loop does not decay)")
    longest = f"{lengths.max() / n_cyl:.0f} cycles"
    which = (f"the log's one window of constant inputs ({longest})" if len(lengths) == 1 else
             f"all {len(lengths)} of the log's windows of constant inputs (the longest {longest})" if short.all() else
             f"{int(short.sum())} of the log's {len(lengths)} windows of constant inputs (the longest {longest})")
    msg = (f"{log.source}: observer.steady_state=true: the fixed gains bring an error down to 1 % in {pace} "
           f"(the slowest mode of their closed loop), longer than {which}: the estimates do not settle there; "
           f"the full filter (observer.steady_state=false, the default) starts from its initial covariance and "
           f"takes observer.q_step at every input step")
    warnings.warn(msg, AfrjaxWarning, stacklevel=3)
    return msg


#: a log may run this far (relative) outside the range its parameters were identified on
#: before :func:`warn_operating_range` warns (speed; valve duration: 10 % of the range or 2 deg)
OPERATING_RANGE_TOLERANCE = 0.05


def warn_operating_range(log, params) -> str | None:
    """Warn when the log leaves the operating point its parameters come from
    (``params.operating_point``: speed and valve-duration ranges): the taps, charge
    deviations and the delay in events change with speed and load, so the estimate is an
    extrapolation. **Returns:** the warning text, or ``None``."""
    op = params.operating_point
    parts = []
    for key, unit, tol in (("speed_rpm", "rpm", None), ("ivo_duration_deg", "deg CA", 2.0), ("air_mg", "mg", None)):
        if key not in op or getattr(log, key) is None:
            continue
        lo, hi = (float(v) for v in op[key])
        x = np.asarray(getattr(log, key), dtype=float)
        margin = OPERATING_RANGE_TOLERANCE * hi if tol is None else max(tol, 0.1 * (hi - lo))
        if float(np.min(x)) < lo - margin or float(np.max(x)) > hi + margin:
            parts.append(f"{key} {np.min(x):.6g}..{np.max(x):.6g} {unit} (identified on {lo:.6g}..{hi:.6g})")
    if not parts:
        return None
    msg = (f"{log.source} runs outside the operating point of its parameters: {'; '.join(parts)}; "
           f"taps, charge deviations and the delay in events change with speed and load, so these "
           f"estimates extrapolate (identify on a log at this operating point)")
    warnings.warn(msg, AfrjaxWarning, stacklevel=3)
    return msg


def params_fit_failures(log, params) -> tuple[list, int]:
    """The points of ``params`` (one point, or the points of a map) that fit their
    identification's steady sets far worse than no cylinder differences at all (the test of
    :func:`~afrjax.fit_check.pattern_fit_fails`, from the file's ``fitness`` and
    ``fitness_no_pattern``; the level is this log's mean reading). Files without the
    numbers pass. **Returns:** ``(failing points, number of points)``."""
    from ..fit_check import pattern_fit_fails
    from ..paramsmap import ParamsMap

    points = [p for row in params.points for p in row] if isinstance(params, ParamsMap) else [params]
    y = np.asarray(log.afr_sensor, float)
    level = float(np.nanmean(y)) if np.any(np.isfinite(y)) else np.nan
    bad = [p for p in points if pattern_fit_fails(p.extra.get("fitness"), p.extra.get("fitness_no_pattern"), level)]
    return bad, len(points)


def warn_params_fit(log, params) -> str | None:
    """Warn where :func:`params_fit_failures` finds points: ``identify`` warned, and every
    estimate with them repeats it, since that is where the error shows (OpenWAM's logs with
    the paper's cubic: 30 % off). **Returns:** the warning text, or ``None``."""
    bad, n_points = params_fit_failures(log, params)
    if not bad:
        return None
    worst = max(bad, key=lambda p: float(p.extra["fitness"]) / float(p.extra["fitness_no_pattern"]))
    who = "the parameters" if n_points == 1 else f"{len(bad)} of the map's {n_points} points"
    msg = (f"{log.source}: {who} fit their identification's steady sets worse than no cylinder differences at "
           f"all (fitness {float(worst.extra['fitness']):.3g} against {float(worst.extra['fitness_no_pattern']):.3g}): "
           f"the model does not describe that engine and these estimates are not to be trusted (see identify's "
           f"warning: the air path, the fuel column, the sensor)")
    warnings.warn(msg, AfrjaxWarning, stacklevel=3)
    return msg


def check_air_path(log, params) -> None:
    """Refuse parameters of one air path on a log of the other (one line): their charge
    deviations are relative to another charge (the air-flow cubic's or the ECU's), and the
    log lacks the column the parameters' path reads."""
    from ..data.eventlog import AIR_COLUMNS

    if params.air_path != log.air_path:
        need, have = AIR_COLUMNS[params.air_path], AIR_COLUMNS[log.air_path]
        raise AfrjaxError(f"{log.source}: the parameters come from the {params.air_path} air path ({need}), the log "
                          f"is on the {log.air_path} air path ({have}); identify on a log of this engine's air path"
                          f"{f' or set engine.air_path={params.air_path}' if getattr(log, need) is not None else ''}")


def model_mean_afr(log, ep, valid=None) -> float:
    """The model's mean A/F at the sensor over the events ``valid`` (default all): the gas
    reaches the sensor mixed by mass, so per cycle the air over the fuel, ``sum(A/F_k fuel_k)
    / sum(fuel_k)`` over the cycle's events, with the cylinders' A/F of ``ep``
    (:class:`EventModelParams`), then the mean over the cycles (the sensor's readings count
    alike). Where every pulse of a cycle carries the same fuel (the EMVT logs) that is the
    plain mean; where the cylinders' fuel differs (the charge path) it is below it."""
    model = np.asarray(_cylinder_afr_jit(ep, log.inputs()))
    fuel = np.asarray(log.fuel_mg, dtype=float)
    keep = np.ones(len(fuel), bool) if valid is None else np.asarray(valid, bool)
    n_cyl = log.n_cyl
    cycle = np.arange(len(fuel)) // n_cyl
    w = np.where(keep, fuel, 0.0)
    air = np.bincount(cycle, weights=np.where(keep, model, 0.0) * w)
    fuel_c = np.bincount(cycle, weights=w)
    ok = fuel_c > 0
    return float(np.mean(air[ok] / fuel_c[ok]))


def warn_mean_afr(log, ep) -> None:
    """Warn when the logged mean A/F and the model's (air path and fuel of the log, K of the
    parameters, the cylinders mixed by mass) disagree by more than :data:`MEAN_AFR_TOLERANCE`:
    an offset of the sensor passes into every estimate and no observer can see it from the
    sensor alone."""
    valid = np.isfinite(log.afr_sensor)
    rel = float(np.mean(log.afr_sensor[valid]) / model_mean_afr(log, ep, valid) - 1.0)
    if abs(rel) > MEAN_AFR_TOLERANCE and np.isfinite(rel):
        warnings.warn(f"{log.source}: the logged mean A/F is {100 * rel:+.2f} % off the model's (fuel and air "
                      f"path of the log): a sensor offset or a wrong fuel or air path passes into every "
                      f"estimate", AfrjaxWarning, stacklevel=3)


def input_steps(ivo_duration_deg, fuel_mg, n_cyl: int, load_tol: float = 1e-9):
    """Events whose exhausting cylinder's inputs (valve duration or air charge, fuel) differ
    from its previous cycle's.

    Speed is not an input step: at constant commands the trapped charge per cycle does not
    follow speed (eq. 8 scaled at constant volumetric efficiency), so a speed change, a
    ramp included, gives no ``q_step`` boost and does not end a steady window.

    **Arguments:** the log's load (valve-duration or air-charge, :attr:`EventLog.load
    <afrjax.data.eventlog.EventLog.load>`) and fuel columns, each shape (n_events,);
    ``load_tol``: the relative change of the load that counts (the fuel's is 1e-9).
    **Returns:** shape (n_events,), bool (False in the first cycle).
    """
    changed = np.zeros(len(np.asarray(fuel_mg)), bool)
    for x, tol in ((ivo_duration_deg, load_tol), (fuel_mg, 1e-9)):
        x = np.asarray(x, dtype=float)
        changed[n_cyl:] |= np.abs(x[n_cyl:] - x[:-n_cyl]) > tol * np.maximum(np.abs(x[:-n_cyl]), 1.0)
    return changed


def log_input_steps(log):
    """:func:`input_steps` of a log on its air path. **Returns:** shape (n_events,), bool."""
    return input_steps(log.load, log.fuel_mg, log.n_cyl, log.load_step_tolerance)


def log_constant_segments(log):
    """:func:`constant_segments` of a log on its air path (its ``set`` column included)."""
    return constant_segments(log.load, log.fuel_mg, log.n_cyl, log.set, load_tol=log.load_step_tolerance)


#: a step moves every cylinder alike (:func:`common_steps`) when, for the load and for the
#: fuel, the cylinders' relative changes differ by at most this fraction of the largest
COMMON_STEP_TOL = 0.25


def common_steps(load, fuel_mg, n_cyl: int, steps, tol: float = COMMON_STEP_TOL):
    """Steps that move every cylinder alike: ``n_cyl`` consecutive step events (each
    cylinder once, :func:`input_steps`) whose relative changes from the previous cycle,
    ``(x_k - x_{k-n_cyl}) / x_{k-n_cyl}``, are the same for every cylinder within ``tol``
    of the largest, for the load and for the fuel alike (a load change of the whole engine:
    a drive cycle's ramp, a tip-in). Other steps (one cylinder's valve, a trim) are
    cylinder steps.

    **Arguments:** ``load``, ``fuel_mg``: the log's load and fuel columns, shape
    (n_events,); ``steps``: shape (n_events,), bool (:func:`input_steps`).
    **Returns:** ``(start, member)``: shape (n_events,), bool each: the first event of each
    common step, and every event that belongs to one.
    """
    steps = np.asarray(steps, bool)
    n = steps.shape[0]
    rel = []
    for x in (load, fuel_mg):
        x = np.asarray(x, dtype=float)
        d = np.zeros(n)
        d[n_cyl:] = (x[n_cyl:] - x[:-n_cyl]) / np.maximum(np.abs(x[:-n_cyl]), 1e-12)
        rel.append(d)
    start, member = np.zeros(n, bool), np.zeros(n, bool)
    flagged = np.nonzero(steps)[0]
    i = 0
    while i < len(flagged):
        k = int(flagged[i])
        w = slice(k, k + n_cyl)
        if k + n_cyl <= n and steps[w].all() and all(
                np.ptp(d[w]) <= tol * np.max(np.abs(d[w])) for d in rel):
            start[k], member[w] = True, True
            i += n_cyl  # the window's events are the next n_cyl flagged ones
        else:
            i += 1
    return start, member


def step_variance(steps, delay_events, n_cyl: int, n_state: int, q_step: float, common=None) -> np.ndarray:
    """Where a cylinder's A/F may jump, as the observer sees it: an input change at event
    ``k`` reaches the readings ``floor(d_k)`` events later (``d_k``: the delay the samples
    see, :meth:`~afrjax.paramsfile.IdentifiedParams.delay_events_at`); then the changed
    cylinder sits in state ``floor(d_k) mod n_cyl`` (state ``j`` at event ``k`` holds the
    cylinder that exhausted at ``k - j``), and gets the extra variance ``q_step`` there.
    Boosting it at the change itself would let the unchanged readings of the delay undo it.

    A step that moves every cylinder alike (``common``, :func:`common_steps`) is one jump
    shared by all cylinders: ``q_step`` times the all-ones block on the ``n_cyl`` cylinder
    states (rank one: the common level may jump, the pattern between the cylinders may
    not), placed where its first cylinder reaches the readings; its events get no
    cylinder boost. Where the imbalance stays as the load changes (a drive cycle),
    boosting each cylinder would make the observer learn the pattern anew after every
    load change; with noise and a small pattern margin that costs more than it gains.

    **Arguments:** ``steps``: shape (n_events,), bool (:func:`input_steps`);
    ``delay_events``: scalar or shape (n_events,); ``common``: None or ``(start, member)``
    of :func:`common_steps`. **Returns:** shape (n_events, n_state), the variances of a
    diagonal, where no common step occurs; else shape (n_events, n_state, n_state).
    """
    steps = np.asarray(steps, bool)
    n = steps.shape[0]
    shift = np.floor(np.maximum(np.broadcast_to(np.asarray(delay_events, float), (n,)), 0.0)).astype(int)
    start = np.zeros(n, bool) if common is None else np.asarray(common[0], bool)
    if common is not None:
        steps = steps & ~np.asarray(common[1], bool)
    q = np.zeros((n, n_state))
    k = np.nonzero(steps)[0]
    at = k + shift[k]
    keep = at < n
    np.add.at(q, (at[keep], shift[k][keep] % n_cyl), float(q_step))
    if not start.any():
        return q
    full = np.zeros((n, n_state, n_state))
    full[:, np.arange(n_state), np.arange(n_state)] = q
    k = np.nonzero(start)[0]
    at = k + shift[k]
    np.add.at(full, at[at < n], np.pad(np.ones((n_cyl, n_cyl)), (0, n_state - n_cyl)) * float(q_step))
    return full


#: how :func:`log_step_variance` boosts a step that moves every cylinder alike
COMMON_STEP_BOOSTS = ("common", "cylinders")


def log_step_variance(log, delay_events, n_state: int, q_step: float, common: str = "common") -> np.ndarray:
    """:func:`step_variance` of a log's input steps on its air path. ``common``: how a step
    that moves every cylinder alike (:func:`common_steps`) is boosted: ``"common"``, one
    jump of the common level; ``"cylinders"``, each cylinder as for its own step (for an
    engine whose imbalance moves with the load)."""
    check_choice(common, COMMON_STEP_BOOSTS, "observer.common_steps", AfrjaxError)
    steps = log_input_steps(log)
    alike = common_steps(log.load, log.fuel_mg, log.n_cyl, steps) if common == "common" else None
    return step_variance(steps, delay_events, log.n_cyl, n_state, q_step, common=alike)


# --- Scores ---------------------------------------------------------------------------

def constant_segments(ivo_duration_deg, fuel_mg, n_cyl: int, set_ids=None, *, load_tol: float = 1e-9):
    """Segments of constant (cycle-periodic) inputs, starting on cycle boundaries.

    The inputs are the valve durations and the fuel (:func:`input_steps`), not the speed:
    a speed ramp at constant commands is one steady segment; a ``set`` column (the speed
    sweep's one set per speed) still splits.

    **Arguments:** the log's valve-duration and fuel columns, each shape (n_events,);
    ``set_ids``: optional ``set`` column. **Returns:** list of ``(start, stop)`` event ranges covering the log.
    """
    changed = input_steps(ivo_duration_deg, fuel_mg, n_cyl, load_tol)
    n = len(changed)
    if set_ids is not None:
        s = np.asarray(set_ids)
        changed[1:] |= s[1:] != s[:-1]
    starts = [0]
    for k in np.nonzero(changed)[0]:
        k = int(k) - int(k) % n_cyl  # the cycle the change happens in
        if k - starts[-1] >= n_cyl:
            starts.append(k)
    return list(zip(starts, starts[1:] + [n]))


def steady_segments(log):
    """:func:`constant_segments` of a log without those in a transition (a negative ``set``,
    e.g. the ``drive-cycle``'s ramps): the segments whose last part the scores call steady."""
    segments = log_constant_segments(log)
    if log.set is None:
        return segments
    s = np.asarray(log.set)
    return [(a, b) for a, b in segments if s[a] >= 0]


def steady_state_mask(segments, n_events: int, fraction: float = 0.5):
    """Events in the last ``fraction`` of each segment. **Returns:** shape (n_events,), bool."""
    mask = np.zeros(n_events, bool)
    for start, stop in segments:
        mask[stop - int(math.floor((stop - start) * fraction)):stop] = True
    return mask


def true_cylinder_afr(afr_cylinder, cylinder, n_cyl: int):
    """Per-event true A/F of every cylinder: its latest exhaust value (held between events).

    **Arguments:** ``afr_cylinder``: shape (n_events,), true A/F of the exhausting cylinder;
    ``cylinder``: shape (n_events,), cylinder numbers (1-based). Before a cylinder's first
    exhaust event its first value is used. **Returns:** shape (n_events, n_cyl).
    """
    afr = np.asarray(afr_cylinder, dtype=float)
    cyl = np.asarray(cylinder)
    out = np.empty((len(afr), n_cyl))
    for c in range(1, n_cyl + 1):
        idx = np.nonzero(cyl == c)[0]
        if idx.size == 0:
            out[:, c - 1] = np.nan
            continue
        latest = np.searchsorted(idx, np.arange(len(afr)), side="right") - 1
        out[:, c - 1] = afr[idx[np.maximum(latest, 0)]]
    return out


class ErrorSummary(NamedTuple):
    """Relative estimation errors (fractions, not %).

    **Fields:** ``steady_max``: all cylinders, steady-state events; ``steady_max_exhausting``:
    the exhausting cylinder's estimate against ``afr_cylinder``, steady-state events;
    ``steady_max_vs_mean``: all cylinders, steady-state events, against each cylinder's mean
    true A/F over the window;
    ``overall_max`` / ``overall_max_exhausting``: the same over all events;
    ``settling_cycles``: shape (n_segments,), NaN where a segment never settles;
    ``settling_cycles_vs_mean``: the same against each cylinder's mean true A/F over the
    segment's steady-state window (for plants whose true A/F scatters from cycle to cycle);
    ``segments``: the ``(start, stop)`` ranges; ``settle_tol``.
    """

    steady_max: float
    steady_max_exhausting: float
    steady_max_vs_mean: float
    overall_max: float
    overall_max_exhausting: float
    settling_cycles: np.ndarray
    segments: list
    settle_tol: float
    settling_cycles_vs_mean: np.ndarray | None = None


def settling_cycles(rel_err, segments, n_cyl: int, tol: float) -> np.ndarray:
    """Cycles from each segment's start after which ``rel_err`` stays ``<= tol`` to its end.

    **Arguments:** ``rel_err``: shape (n_events,), e.g. the largest relative error over the
    cylinders. **Returns:** shape (n_segments,), whole cycles (NaN: never settles).
    """
    out = []
    for start, stop in segments:
        above = np.nonzero(~(np.asarray(rel_err[start:stop]) <= tol))[0]
        if above.size == 0:
            out.append(0.0)
        elif above[-1] == stop - start - 1:
            out.append(math.nan)
        else:
            out.append(float(math.ceil((above[-1] + 1) / n_cyl)))
    return np.asarray(out)


def estimation_errors(afr_est, afr_cylinder_est, log, *, fraction: float = 0.5,
                      settle_tol: float = 0.01, min_segment_cycles: int = 0) -> ErrorSummary:
    """Score estimates against a log's ``afr_cylinder`` (see the module docstring).

    **Arguments:** ``afr_est``: shape (n_events, n_cyl); ``afr_cylinder_est``: shape
    (n_events,); ``log``: an :class:`~afrjax.data.eventlog.EventLog` with ``afr_cylinder``;
    ``min_segment_cycles``: score only segments at least this many cycles long (e.g. 2 drops
    the one-cycle segments where the cylinders' steps fall into different cycles).
    """
    if log.afr_cylinder is None:
        raise AfrjaxError(f"{log.source}: no afr_cylinder column to score against")
    n_cyl = log.n_cyl
    segments = [s for s in steady_segments(log) if s[1] - s[0] >= min_segment_cycles * n_cyl]
    mask = steady_state_mask(segments, log.n_events, fraction)
    true = true_cylinder_afr(log.afr_cylinder, log.cylinder, n_cyl)
    rel = np.abs(np.asarray(afr_est) - true) / np.abs(true)
    rel_exh = np.abs(np.asarray(afr_cylinder_est) - log.afr_cylinder) / np.abs(log.afr_cylinder)
    worst = np.nanmax(rel, axis=1)
    fmax = lambda x: float(np.nanmax(x)) if np.size(x) else math.nan
    vs_mean = []
    worst_vs_mean = np.full(log.n_events, np.nan)
    for start, stop in segments:
        window = np.nonzero(mask[start:stop])[0] + start
        if window.size:
            mean = np.nanmean(true[window], axis=0)
            vs_mean.append(np.abs(np.asarray(afr_est)[window] - mean) / np.abs(mean))
            worst_vs_mean[start:stop] = np.nanmax(np.abs(np.asarray(afr_est)[start:stop] - mean) / np.abs(mean),
                                                  axis=1)
    return ErrorSummary(fmax(rel[mask]), fmax(rel_exh[mask]),
                        fmax(np.concatenate(vs_mean)) if vs_mean else math.nan, fmax(rel),
                        fmax(rel_exh), settling_cycles(worst, segments, n_cyl, settle_tol),
                        segments, settle_tol,
                        settling_cycles(worst_vs_mean, segments, n_cyl, settle_tol))


def window_mean_estimate(log, *, fraction: float = 0.5) -> np.ndarray:
    """The trivial estimator: every cylinder = the sensor's mean over the steady window.

    Per constant-input segment (:func:`constant_segments`, as the scores use), every
    cylinder's estimate at every event of the segment is the mean sensor reading over the
    segment's steady-state window (its last ``fraction``). It ignores the pattern
    altogether, so the individual estimates are worth what they beat it by.

    **Arguments:** ``log``: an :class:`~afrjax.data.eventlog.EventLog`. **Returns:** shape
    (n_events, n_cyl).
    """
    n_cyl = log.n_cyl
    segments = steady_segments(log)
    mask = steady_state_mask(segments, log.n_events, fraction)
    y = np.asarray(log.afr_sensor, dtype=float)
    out = np.full((log.n_events, n_cyl), np.nan)
    for start, stop in segments:
        window = np.nonzero(mask[start:stop])[0] + start
        if window.size and np.any(np.isfinite(y[window])):
            out[start:stop] = np.nanmean(y[window])
    return out


def trivial_estimation_errors(log, *, fraction: float = 0.5, settle_tol: float = 0.01,
                              min_segment_cycles: int = 0) -> ErrorSummary:
    """:func:`estimation_errors` of :func:`window_mean_estimate` (the trivial estimator)."""
    est = window_mean_estimate(log, fraction=fraction)
    return estimation_errors(est, est[:, 0], log, fraction=fraction, settle_tol=settle_tol,
                             min_segment_cycles=min_segment_cycles)
