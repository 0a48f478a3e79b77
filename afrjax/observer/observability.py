"""Observability of an observer model, and which cylinder pattern a deficient one hides.

For the (periodic) model ``z(k) = F[p(k)] z(k-1)``, ``y(k) = H[p(k)] z(k)`` the
observability matrix stacks ``H[p(k)] F[p(k)] ... F[p(1)]`` for events ``k = 0 ..
n_state * n_per - 1`` (``n_state`` cycles of the phase sequence; for a periodic system
that many cycles reach the full rank if any number does). Its null space holds the initial
states that leave no trace in the readings. Example: with ``"tustin"`` the numerator
``1 + z^-1`` vanishes at ``z = -1``, so the pattern that alternates in firing order
(``+, -, +, -``) is never seen.
"""
from __future__ import annotations

import warnings
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from .._export import exported_jit
from ..errors import AfrjaxWarning
from ..plant.airflow import event_period_s
from ..plant.firing_order import FiringOrder
from .models import ObserverModel


def observability_matrix(model: ObserverModel, cycle_phase, n_cycles: int | None = None):
    """Stack ``H[p(k)] Phi(k)``, ``Phi(k) = F[p(k)] ... F[p(1)]`` (``Phi(0) = I``).

    **Arguments:** ``cycle_phase``: shape (n_per,), the phase indices of one cycle starting
    at event 0; ``n_cycles``: static number of cycles (default ``n_state``).

    **Returns:** shape (n_cycles * n_per, n_state): maps the state at event 0 to the
    noise-free readings.
    """
    cycle_phase = jnp.asarray(cycle_phase, jnp.int32)
    n = model.F.shape[-1]
    n_cycles = n if n_cycles is None else n_cycles
    phases = jnp.tile(cycle_phase, n_cycles)
    eye = jnp.eye(n, dtype=model.F.dtype)

    def step(Phi, p):
        Phi = model.F[p] @ Phi
        return Phi, model.H[p] @ Phi

    _, rows = jax.lax.scan(step, eye, phases[1:])
    return jnp.concatenate([model.H[phases[0]][None], rows])


_observability_matrix_jit = exported_jit(observability_matrix, static_argnames=("n_cycles",))


class ObservabilityReport(NamedTuple):
    """Result of :func:`check_observability` (numpy).

    **Fields:** ``rank``, ``n_state``; ``singular_values`` of the observability matrix
    (scaled to the largest); ``patterns``: shape (n_hidden, n_cyl), unit-max patterns over
    cylinders 1..n_cyl (cylinder-number order) that the readings cannot see (one row per
    null-space direction, cylinder part only); ``message``: the warning text or ``""``.
    """

    rank: int
    n_state: int
    singular_values: np.ndarray
    patterns: np.ndarray
    message: str


def _describe(pattern: np.ndarray, firing_order) -> str:
    signs = " ".join(f"{v:+.2f}" for v in pattern)
    up = [str(i + 1) for i, v in enumerate(pattern) if v > 1e-6]
    down = [str(i + 1) for i, v in enumerate(pattern) if v < -1e-6]
    fo = FiringOrder.of(firing_order).cylinders
    in_order = np.asarray(pattern)[FiringOrder(fo).cylinder_of_phase]
    alt = np.array([(-1.0) ** j for j in range(len(fo))])
    tag = ""
    if len(fo) % 2 == 0 and (np.allclose(in_order, alt, atol=1e-6) or np.allclose(in_order, -alt, atol=1e-6)):
        tag = f", alternating in firing order {'-'.join(map(str, fo))}"
    return f"[{signs}] over cylinders 1..{len(fo)} (cylinders {','.join(up) or '-'} against {','.join(down) or '-'}{tag})"


def check_observability(model: ObserverModel, firing_order, n_cyl: int, *, first_cylinder=None,
                        rtol: float = 1e-8, warn: bool = True, label: str = "observer model"
                        ) -> ObservabilityReport:
    """Rank of the observability matrix over full cycles; warn if it is deficient.

    **Arguments:** ``model``: one model (no batch axes); ``firing_order``: cylinder
    numbers; ``n_cyl``: number of cylinder states (the first ``n_cyl`` of the state);
    ``first_cylinder``: cylinder number exhausting at event 0 (default
    ``firing_order[0]``); ``rtol``: singular values below ``rtol`` times the largest count
    as zero; ``warn``: issue an :class:`~afrjax.errors.AfrjaxWarning` if rank-deficient.

    **Returns:** :class:`ObservabilityReport`.
    """
    order = FiringOrder.of(firing_order)
    fo = order.cylinders
    first = fo[0] if first_cylinder is None else int(first_cylinder)
    start = order.phase_of(first)
    cycle_cyl = order.starting_at(first).cylinder_of_phase
    n_phase = model.F.shape[-3]
    cycle_phase = cycle_cyl % n_phase if n_phase > 1 else np.zeros(1, int)
    O = np.asarray(_observability_matrix_jit(model, cycle_phase), dtype=float)
    n = O.shape[1]
    _, s, vt = np.linalg.svd(O)
    s_full = np.zeros(n)
    s_full[: len(s)] = s
    scale = s_full[0] if s_full[0] > 0 else 1.0
    s_rel = s_full / scale
    rank = int(np.sum(s_rel > rtol))
    null = vt[rank:]  # O has at least n rows, so vt is (n, n)
    # state index j at event 0 is the cylinder exhausting at event -j
    pos = order.phase_of_cylinder
    patterns = []
    for v in null:
        cyl_part = np.zeros(n_cyl)
        for c in range(n_cyl):
            j = (start - pos[c]) % n_cyl
            cyl_part[c] = v[j]
        m = np.max(np.abs(cyl_part))
        if m < 1e-9:
            continue
        cyl_part = cyl_part / m
        first_nz = cyl_part[np.nonzero(np.abs(cyl_part) > 1e-6)[0][0]]
        patterns.append(cyl_part * np.sign(first_nz))
    patterns = np.array(patterns).reshape(-1, n_cyl)
    message = ""
    if rank < n:
        hidden = "; ".join(_describe(p, fo) for p in patterns) or "a sensor-state direction"
        message = (f"{label} is not observable (observability rank {rank} of {n}): the "
                   f"readings cannot see the A/F pattern {hidden}; that part of the estimate "
                   f"stays at its initial value")
        if warn:
            warnings.warn(message, AfrjaxWarning, stacklevel=2)
    return ObservabilityReport(rank, n, s_rel, patterns, message)


def pattern_margin(c, time_constant_s, delay_events, period_s, *, n_cyl: int,
                   discretisation: str = "zoh"):
    """How well the sensor sees a cylinder pattern: the smallest gain of taps, delay and lag
    at the cycle harmonics ``z_m = exp(2 pi i m / n_cyl)``, ``m = 1 .. n_cyl - 1``, relative
    to the DC gain.

    A pattern repeated every cycle reaches the sensor through these gains alone; 0 means
    that a pattern (e.g. the one alternating in firing order, ``m = n_cyl / 2``) leaves no
    trace and the model is not observable. **Arguments** (broadcasting): ``c``: shape
    (n_taps,); ``time_constant_s`` [s]; ``delay_events``: the delay the model sees
    (:func:`~afrjax.plant.sensor.event_delay`); ``period_s`` [s]. **Returns:** in [0, 1],
    the shape of the broadcast ``delay_events`` and ``period_s``.
    """
    from ..plant.mixing import taps_response
    from ..plant.sensor import delay_response, lag_response

    m = np.arange(1, n_cyl)
    z = jnp.exp(2j * jnp.pi * m / n_cyl)  # (n_cyl - 1,)
    d = jnp.asarray(delay_events)[..., None]
    ts = jnp.asarray(period_s)[..., None]
    gain = lambda zz: jnp.abs(taps_response(c, zz) * delay_response(d, zz)
                              * lag_response(time_constant_s, ts, zz, discretisation))
    return jnp.min(gain(z), axis=-1) / gain(jnp.ones((1,), z.dtype))[..., 0]


_pattern_margin_jit = exported_jit(pattern_margin, static_argnames=("n_cyl", "discretisation"))


def best_sample_phase_deg(c, time_constant_s, delay_s, period_s, *, n_cyl: int,
                          discretisation: str = "zoh", n_grid: int = 72):
    """The sampling instant after each exhaust BDC where the cylinder pattern is best seen.

    Maximises :func:`pattern_margin` over phases in ``[0, 720 / n_cyl)`` deg CA that keep
    the seen delay non-negative: a grid of ``n_grid`` phases plus the phase that makes the
    seen delay a whole number of events (where the fractional delay's interpolation does not
    attenuate the pattern). One sample per event (an ECU's budget).

    **Arguments:** as :func:`pattern_margin`, with the physical ``delay_s`` [s] and
    ``period_s`` scalar or shape (n_events,). **Returns:** ``(phase_deg, margin)``, numpy,
    each of the shape of ``period_s``.
    """
    from ..plant.sensor import event_angle_deg, event_delay

    ev = event_angle_deg(n_cyl)
    ts = np.asarray(period_s, dtype=float)
    d = np.asarray(delay_s, dtype=float) / ts
    whole = (d - np.floor(d)) * ev  # the seen delay becomes floor(d)
    grid = np.arange(n_grid) * ev / n_grid
    phases = np.concatenate([np.broadcast_to(grid[:, None] if ts.ndim else grid, (n_grid,) + ts.shape),
                             whole[None]], axis=0)  # (n_grid + 1, ...)
    seen = np.asarray(event_delay(delay_s, ts, phases, n_cyl=n_cyl))
    margin = np.asarray(_pattern_margin_jit(jnp.asarray(c), time_constant_s, seen, ts, n_cyl=n_cyl,
                                            discretisation=discretisation))
    margin = np.where(seen >= -1e-12, margin, -1.0)
    best = np.argmax(margin, axis=0)
    pick = lambda a: np.take_along_axis(a, best[None], axis=0)[0]
    return pick(phases), pick(margin)


#: an event whose pattern margin is below this fraction of the margin with its seen delay
#: rounded to whole events (no interpolation: the best instant) is poorly sampled
SAMPLING_MARGIN_RATIO = 0.1
#: :func:`sampling_phase_warning` warns where at least this fraction of a log's events is
#: poorly sampled (a speed ramp passes the half events briefly: 6 % of the events of a
#: default drive cycle; a log at one speed sampled at a half event: all of them)
POORLY_SAMPLED_FRACTION = 0.25


def whole_delay_events(seen_delay):
    """The seen delay [events] rounded to whole events (not below 0): the best sampling
    instant's, where the fractional delay's interpolation attenuates nothing (numpy)."""
    return np.maximum(np.round(np.asarray(seen_delay, dtype=float)), 0.0)


def sampling_phase_warning(margin, margin_whole, seen_delay, phase_deg, delay_s, weight=None, *, n_cyl: int,
                           source: str = "") -> str | None:
    """A warning where at least :data:`POORLY_SAMPLED_FRACTION` of a log's events see the
    cylinder pattern with less than :data:`SAMPLING_MARGIN_RATIO` of the
    :func:`pattern_margin` they would have with their seen delay rounded to whole events
    (the best instant: the fractional delay's interpolation, ``(1 - f) + f z^-1``, attenuates
    every harmonic, the alternating one to ``|1 - 2 f|``). Either the sampling instant or the
    parameters' delay is off there.

    **Arguments** (numpy, one shape: the events, or distinct (speed, phase) pairs with
    ``weight`` their numbers of events): ``margin``, ``margin_whole``: the pattern margins at
    the seen delay and at :func:`whole_delay_events` of it; ``seen_delay`` [events]; ``phase_deg``: the sampling
    instants [deg CA after the exhaust BDC]; ``delay_s``: the parameters' delay [s].
    **Returns:** the message (naming the worst event's instant, its seen delay and the
    instant that makes it whole), or ``None``.
    """
    from ..plant.sensor import event_angle_deg

    margin, whole = np.asarray(margin, float), np.asarray(margin_whole, float)
    w = np.ones_like(margin) if weight is None else np.asarray(weight, float)
    ratio = margin / np.maximum(whole, np.finfo(float).tiny)
    poor = ratio < SAMPLING_MARGIN_RATIO
    fraction = float(np.sum(w[poor]) / np.sum(w))
    if fraction < POORLY_SAMPLED_FRACTION:
        return None
    k = int(np.argmin(ratio))
    seen, phase, ev = float(np.asarray(seen_delay)[k]), float(np.asarray(phase_deg)[k]), event_angle_deg(n_cyl)
    best = (phase + (seen - round(seen)) * ev) % ev  # where the samples would see a whole delay
    best = 0.0 if best > ev - 1e-9 else best  # (a rounding below 0 is 0, not ev)
    return (f"{source}: {100 * fraction:.0f} % of the events are sampled where the cylinder pattern hardly "
            f"reaches the sensor: at {phase:.3g} deg CA after the exhaust BDC the samples see the parameters' "
            f"delay ({1e3 * float(np.asarray(delay_s)[k]):.3g} ms) as {seen:.2f} events, a pattern margin of "
            f"{margin[k]:.2g} against {whole[k]:.2g} at {best:.3g} deg, where that delay is whole; the "
            f"individual estimates there are weak (their errors grow as the margin's inverse): either the "
            f"sampling instant (sensor.sample_phase_deg, the ECU's) or the delay is off")


def _pair_margins(log, params):
    """``(phase_deg, seen_delay, margin, margin_whole, n_events)`` of the log's distinct
    (speed, sampling phase) pairs (a few in most logs), each shape (n_pairs,): the pattern
    margins at the seen delay and at :func:`whole_delay_events` of it, in one program."""
    speed = np.asarray(log.speed_rpm, dtype=float)
    pairs, counts = np.unique(np.stack([speed, log.phase_deg()]), axis=1, return_counts=True)
    period = np.asarray(event_period_s(pairs[0], log.n_cyl))
    seen = np.asarray(params.delay_events_at(period, pairs[1]), dtype=float)
    m, mw = np.asarray(_pattern_margin_jit(jnp.asarray(params.c), float(params.time_constant_s),
                                           jnp.asarray(np.stack([seen, whole_delay_events(seen)])),
                                           jnp.asarray(period), n_cyl=log.n_cyl,
                                           discretisation=params.discretisation))
    return pairs[1], seen, m, mw, counts


def log_pattern_margin(log, params) -> float:
    """The smallest :func:`pattern_margin` over a log's events for identified parameters
    (:class:`~afrjax.paramsfile.IdentifiedParams`): each event at its period and sampling
    phase. Estimation errors grow about as its inverse (the cylinder pattern that reaches
    the sensor, against its noise)."""
    return float(np.min(_pair_margins(log, params)[2]))


def warn_sampling_phase(log, params) -> str | None:
    """:func:`sampling_phase_warning` over the log's events, for identified parameters with a
    delay in seconds (a version-1 file's delay in events does not move with the sampling
    instant); warns (:class:`~afrjax.errors.AfrjaxWarning`) and returns the message, or
    ``None``."""
    if params.delay_s is None:
        return None
    phase, seen, m, mw, counts = _pair_margins(log, params)
    msg = sampling_phase_warning(m, mw, seen, phase, np.full(len(m), params.delay_s), counts, n_cyl=log.n_cyl,
                                 source=log.source)
    if msg:
        warnings.warn(msg, AfrjaxWarning, stacklevel=2)
    return msg
