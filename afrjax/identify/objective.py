"""The identification objective (paper eq. 17): ``f = 100 * RMSE`` of the sensor trace.

An objective is a residual function ``residuals(params, data, spec) -> r`` (shape (M,))
with ``sum r^2 + offset(data) = `` the sum of squared sensor errors over the ``n_samples``
used samples, so that

    f(theta) = 100 * sqrt((sum r^2 + offset) / n_samples).

The residual form serves DE (through ``f``), Gauss-Newton / Levenberg-Marquardt polish
(through ``r``) and the Fisher information ``J^T J`` (identifiability).

Built in:

- ``steady`` -- steady-state sets through the closed-form periodic steady state
  (:func:`~afrjax.plant.event_model.periodic_steady_state`, no simulation):
  ``r_sp = sqrt(n_sp) (mean_sp - yhat_sp)``, ``offset`` the within-phase scatter.
  With the sensor known, DE evaluates it through :class:`SteadyNormalForm`: the sets
  reduced once to an ``n_cyl^2``-square quadratic form, so a candidate costs a small
  matrix-vector product whatever the number of sets.
- ``simulate`` -- any log through :func:`~afrjax.plant.event_model.simulate`:
  ``r_k = w_k (y_k - yhat_k)``, missing samples ``w_k = 0``.

Further objectives (the observer's one-step prediction error) plug in through
:func:`register_objective`. A non-finite value of ``f`` becomes ``+inf``.
"""
from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from .. import _export
from ..errors import AfrjaxError
from ..plant.airflow import event_period_s
from ..plant.event_model import (EventModelParams, circular_convolve, cylinder_afr,
                                  periodic_sensor, periodic_steady_state, periodic_taps, simulate)
from .datasets import SteadyData, TransientData
from .evolution import finite_or_inf
from .space import Space, SpaceLayout, to_params


@dataclass(frozen=True)
class ObjectiveSpec:
    """Static choices of an objective (hashable: it selects compiled code)."""

    kind: str = "steady"
    discretisation: str = "zoh"
    max_delay_events: int = 12
    #: "afr" or "mass" (:mod:`afrjax.plant.mixing`); :func:`data_spec` gives "afr" where
    #: the two are one model on the data, so the normal form serves them
    mixing: str = "afr"
    #: mixing by mass: the side the charge deviation K is on, "air" or "fuel"
    #: (:func:`~afrjax.plant.event_model.mixing_fuel_mg`), or :data:`SIDE_FROM_SPACE`
    deviation: str = "air"


#: ``ObjectiveSpec.deviation`` that reads the side from the search space
#: (:attr:`~afrjax.identify.space.Space.fuel_share`: 0 air, 1 fuel), a traced number: one
#: compiled program then fits either side (the polish of ``mixing.deviation=auto``)
SIDE_FROM_SPACE = "space"


@dataclass(frozen=True)
class Objective:
    """A registered objective.

    **Fields:** ``residuals(params, data, spec) -> r`` (shape (M,)); ``offset(data)``: the
    part of the sum of squares that no parameter changes; ``n_samples(data)``;
    ``prepare(log, settings, dtype=None) -> (data, DataInfo)``: the data pytree of a log
    (``None`` for the built-in ones, which :func:`afrjax.identify.pipeline.prepare` knows).

    The hook for the observer's one-step prediction error: ``register_objective(Objective(
    "observer", residuals=<innovations of the filter run with params>, offset=lambda d:
    0.0 * d.n_samples, n_samples=lambda d: d.n_samples, prepare=<log -> data>))``; the
    config's ``identify.objective`` offers it once it is added to its choices.
    """

    name: str
    residuals: Callable
    offset: Callable
    n_samples: Callable
    prepare: Callable | None = None


def _steady_residuals(params: EventModelParams, data: SteadyData, spec: ObjectiveSpec):
    # phase-major (n_cyl, n_sets) throughout: the closed form vectorises along the sets, and
    # the residuals come out in that order (phase 0 of every set first)
    ci = jax.tree.map(lambda x: x.T, data.cycle_inputs)
    y = periodic_steady_state(params, ci, discretisation=spec.discretisation, mixing=spec.mixing,
                              deviation=spec.deviation).afr_sensor
    count, mean = data.count.T, data.afr_mean.T
    used = count > 0
    r = jnp.where(used, jnp.sqrt(count) * (mean - jnp.where(used, y, 0.0)), 0.0)
    return r.reshape(-1)


class SteadyNormalForm(NamedTuple):
    """The steady objective with the sensor known, reduced to ``n_cyl^2`` numbers per
    unknown (a pytree; leaves may carry a batch axis).

    With ``T``, ``delay`` and the air-flow cubic fixed, every set's sensor prediction is
    bilinear in the folded taps ``g = periodic_taps(c)`` and ``w = 1 + K``:
    ``yhat = A z`` with ``z = vec(g w^T)`` (shape (n_cyl^2,)) and ``A`` from the data. The
    count-weighted sum of squares is then the quadratic
    ``|r0|^2 - 2 h^T dz + dz^T G dz`` in ``dz = z - z0`` (``G = A^T A``, ``h = A^T r0``,
    ``r0 = y - A z0``): per candidate an ``n_cyl^2``-square product, whatever the number of
    sets. The reference ``z0`` (equal taps, ``K = 0``) keeps the terms near the size of the
    residual instead of the size of the readings (a factor of about 200 here), so the
    cancellation costs about 1e-13 of the sum in float64 and 3e-5 in float32.

    **Fields:** ``G``: shape (n_cyl^2, n_cyl^2); ``h``, ``z0``: shape (n_cyl^2,);
    ``r0_sq``: shape (), ``|r0|^2`` plus the within-phase scatter.
    """

    G: jax.Array
    h: jax.Array
    z0: jax.Array
    r0_sq: jax.Array


def steady_normal_form(params: EventModelParams, data: SteadyData, spec: ObjectiveSpec
                       ) -> SteadyNormalForm:
    """:class:`SteadyNormalForm` of ``data`` for the sensor and air flow of ``params``
    (its ``K`` and ``c`` are not used)."""
    ci = jax.tree.map(lambda x: x.T, data.cycle_inputs)  # phase-major (n_cyl, n_sets)
    n = ci.cylinder.shape[0]
    base = cylinder_afr(params._replace(K=jnp.zeros_like(params.K)), ci)  # A/F at K = 0
    period_s = event_period_s(jnp.mean(ci.speed_rpm, axis=0), params.K.shape[-1])
    sensor = periodic_sensor(params, period_s, n, spec.discretisation)  # (n, n_sets)
    weight = jnp.sqrt(jnp.where(data.count.T > 0, data.count.T, 0.0))
    # column (j, i): the sensor's response to cylinder i's A/F through folded tap j, i.e.
    # circ(sensor, roll(base * [cylinder == i], j)) = roll(circ(sensor, base * [cylinder == i]), j):
    # one convolution for all cylinders, then the n shifts (a few programs' ops instead of
    # n^2 convolutions: the normal form is built once per DE run, in its first program)
    own = base[:, :, None] * (ci.cylinder[:, :, None] == jnp.arange(n))  # (n, n_sets, n_cyl)
    resp = circular_convolve(sensor[:, :, None], own)  # (n phases, n_sets, n_cyl)
    shift = (np.arange(n)[:, None] - np.arange(n)[None, :]) % n  # [p, j] = (p - j) mod n
    A = (weight[:, None, :, None] * resp[shift]).transpose(0, 2, 1, 3).reshape(-1, n * n)  # (M, n^2), z index j * n + i
    y = (weight * jnp.where(data.count.T > 0, data.afr_mean.T, 0.0)).reshape(-1)
    z0 = jnp.full((n * n,), 1.0 / n, A.dtype)  # equal taps, K = 0
    r0 = y - A @ z0
    return SteadyNormalForm(A.T @ A, A.T @ r0, z0, jnp.sum(r0 * r0) + data.scatter)


def data_spec(spec: ObjectiveSpec, datas) -> ObjectiveSpec:
    """``spec`` for these data: mixing by mass becomes ``"afr"`` where every pulse of each
    steady set (or of each whole log, objective ``simulate``) carries the same fuel and K is
    on the air -- the two models are one there, and the steady normal form applies.

    **Arguments:** ``datas``: the prepared data pytrees (:class:`SteadyData` or
    :class:`TransientData`); other objectives keep ``spec``."""
    from ..plant.mixing import check_mixing, fuel_is_common, fuel_is_common_by_row

    check_mixing(spec.mixing)
    if spec.mixing == "afr" or spec.kind not in ("steady", "simulate") or spec.deviation != "air":
        return spec  # (with K on the fuel the pulses' fuel differs wherever K does)
    for d in datas:
        if spec.kind == "steady":  # each set's phases
            common = bool(np.all(fuel_is_common_by_row(d.cycle_inputs.fuel_mg, np.asarray(d.count) > 0)))
        else:
            common = fuel_is_common(d.inputs.fuel_mg)
        if not common:
            return spec
    return replace(spec, mixing="afr")


def steady_fitness_normal_form(params: EventModelParams, form: SteadyNormalForm, data: SteadyData):
    """Eq. 17 from :class:`SteadyNormalForm` (equal to :func:`fitness` of the steady
    objective for the same sensor, to rounding); non-finite -> ``+inf``. Shape ()."""
    n = params.K.shape[-1]
    dz = (periodic_taps(params.c, n)[:, None] * (1.0 + params.K)[None, :]).reshape(-1) - form.z0
    sse = form.r0_sq - 2.0 * form.h @ dz + dz @ (form.G @ dz)
    f = 100.0 * jnp.sqrt(jnp.maximum(sse, 0.0) / data.n_samples)
    return finite_or_inf(f)


def _simulate_residuals(params: EventModelParams, data: TransientData, spec: ObjectiveSpec):
    # the delay each sample sees (a speed or sampling phase that varies over the log)
    params = params._replace(delay_events=params.delay_events * data.delay_scale + data.delay_offset)
    trace = simulate(params, data.inputs, discretisation=spec.discretisation,
                     max_delay_events=spec.max_delay_events, mixing=spec.mixing, deviation=spec.deviation)
    used = data.weight > 0
    return jnp.where(used, data.weight * (data.afr_sensor - jnp.where(used, trace.afr_sensor, 0.0)), 0.0)


OBJECTIVES: dict[str, Objective] = {
    "steady": Objective("steady", _steady_residuals, lambda d: d.scatter, lambda d: d.n_samples),
    "simulate": Objective("simulate", _simulate_residuals, lambda d: 0.0 * d.n_samples,
                          lambda d: d.n_samples),
}


_export.KEY_SOURCES.append(lambda: OBJECTIVES)  # programs that look an objective up by name


def register_objective(objective: Objective) -> None:
    """Add an objective (e.g. the observer's one-step prediction error) by its name."""
    OBJECTIVES[objective.name] = objective


def get_objective(name: str) -> Objective:
    if name not in OBJECTIVES:
        raise AfrjaxError(f"objective {name!r} is not available here; known: {', '.join(OBJECTIVES)}")
    return OBJECTIVES[name]


def residuals(params: EventModelParams, data, spec: ObjectiveSpec):
    """Residual vector of ``params`` on ``data`` (shape (M,)); see the module docstring."""
    return get_objective(spec.kind).residuals(params, data, spec)


def fitness_from_residuals(r, data, spec: ObjectiveSpec):
    """``100 * RMSE`` from residuals; non-finite -> ``+inf``. Shape ()."""
    obj = get_objective(spec.kind)
    f = 100.0 * jnp.sqrt((jnp.sum(r * r) + obj.offset(data)) / obj.n_samples(data))
    return finite_or_inf(f)


def fitness(params: EventModelParams, data, spec: ObjectiveSpec):
    """Eq. 17, ``f = 100 * RMSE(L_sen, L_sen_hat(params))``; non-finite -> ``+inf``."""
    return fitness_from_residuals(residuals(params, data, spec), data, spec)


def _side_of(space: Space, spec: ObjectiveSpec) -> ObjectiveSpec:
    """``spec`` with the side :data:`SIDE_FROM_SPACE` read from ``space`` (a number)."""
    return replace(spec, deviation=space.fuel_share) if spec.deviation == SIDE_FROM_SPACE else spec


def unit_residuals(u, space: Space, data, *, layout: SpaceLayout, spec: ObjectiveSpec):
    """Residuals of the search vector ``u`` (shape (D,), unit cube)."""
    return residuals(to_params(layout, space, u), data, _side_of(space, spec))


def unit_fitness(u, space: Space, data, *, layout: SpaceLayout, spec: ObjectiveSpec):
    """Fitness of the search vector ``u`` (shape (D,), unit cube); non-finite -> ``+inf``."""
    return fitness(to_params(layout, space, u), data, _side_of(space, spec))
