"""The search space: a box-bounded vector <-> :class:`~afrjax.plant.event_model.EventModelParams`.

The optimisers work on ``u`` in the unit cube ``[0, 1]^D``; each coordinate maps linearly
onto its bounds. The layout of ``u`` (static, :class:`SpaceLayout`):

- ``K_1 .. K_n`` -- charge deviations, cylinder-number order, in ``K_bounds``;
- ``s_1 .. s_(m-1)`` -- stick-breaking fractions in ``[0, 1]``, mapped to the ``m`` mixing
  taps by :func:`~afrjax.plant.mixing.taps_from_stick`, so every point of the box has
  ``sum c = 1, c >= 0`` and every such ``c`` has a point in the box;
- with ``fit_sensor``: ``time_constant_s`` and ``delay_events`` in their bounds; without it
  they come from :class:`Space` (the known sensor).

:class:`Space` is a pytree (bounds, the known sensor, the air-flow cubic), so it may carry a
batch axis: many data sets with their own bounds or sensors are searched in one call.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import jax.numpy as jnp
import numpy as np

from .._jax import array_module
from ..errors import AfrjaxError
from ..plant import airflow as _airflow
from ..plant.event_model import EventModelParams
from ..plant.mixing import stick_from_taps, taps_from_stick


@dataclass(frozen=True)
class SpaceLayout:
    """Static description of the search vector (hashable: it selects compiled code)."""

    n_cyl: int = 4
    n_taps: int = 4
    fit_sensor: bool = False

    @property
    def dim(self) -> int:
        return self.n_cyl + self.n_taps - 1 + (2 if self.fit_sensor else 0)

    @property
    def names(self) -> tuple[str, ...]:
        """Names of the coordinates of ``u``."""
        return (tuple(f"K_{i + 1}" for i in range(self.n_cyl))
                + tuple(f"s_{j + 1}" for j in range(self.n_taps - 1))
                + (("time_constant_s", "delay_events") if self.fit_sensor else ()))

    @property
    def natural_names(self) -> tuple[str, ...]:
        """Names of the natural parameters ``(K, c[, time_constant_s, delay_events])``."""
        return (tuple(f"K_{i + 1}" for i in range(self.n_cyl))
                + tuple(f"c_{j + 1}" for j in range(self.n_taps))
                + (("time_constant_s", "delay_events") if self.fit_sensor else ()))


class Space(NamedTuple):
    """Bounds and fixed values of the search (a pytree; leaves may carry a batch axis).

    **Fields:**
    - ``lower``, ``upper``: shape (D,), bounds of the natural value of each coordinate of
      ``u`` (the stick fractions have ``[0, 1]``).
    - ``time_constant_s``, ``delay_events``: the known sensor, used when it is not fitted.
    - ``airflow_coeffs``: shape (4,); ``airflow_speed_rpm``: the air-flow cubic.
    - ``fuel_share``: shape (), the side of K where the objective reads it from the space
      (:data:`~afrjax.identify.objective.SIDE_FROM_SPACE`): 0 on the air, 1 on the fuel
      (:func:`~afrjax.plant.event_model.mixing_fuel_mg`); other objectives ignore it.
    """

    lower: jnp.ndarray
    upper: jnp.ndarray
    time_constant_s: jnp.ndarray
    delay_events: jnp.ndarray
    airflow_coeffs: jnp.ndarray
    airflow_speed_rpm: jnp.ndarray
    fuel_share: jnp.ndarray


def check_bounds(name: str, bounds) -> tuple[float, float]:
    """``bounds`` as ``(low, high)`` floats, or a one-line :class:`AfrjaxError`."""
    try:
        lo, hi = (float(b) for b in bounds)
    except (TypeError, ValueError):
        raise AfrjaxError(f"{name} must be two numbers [low, high], got {bounds!r}") from None
    if not (np.isfinite(lo) and np.isfinite(hi)):
        raise AfrjaxError(f"{name} must be finite, got [{lo}, {hi}]")
    if not lo < hi:
        raise AfrjaxError(f"{name} must have low < high, got [{lo}, {hi}]")
    return lo, hi


def check_sensor_bounds(time_constant_bounds_s, delay_bounds_events):
    """The sensor's search box as ``((t_lo, t_hi), (d_lo, d_hi))``: finite, ordered, a
    positive time constant and a non-negative delay (one-line :class:`AfrjaxError`)."""
    t_lo, t_hi = check_bounds("time_constant_bounds_s", time_constant_bounds_s)
    d_lo, d_hi = check_bounds("delay_bounds_events", delay_bounds_events)
    if t_lo <= 0:
        raise AfrjaxError(f"time_constant_bounds_s must be positive, got [{t_lo}, {t_hi}]")
    if d_lo < 0:
        raise AfrjaxError(f"delay_bounds_events must be non-negative, got [{d_lo}, {d_hi}]")
    return (t_lo, t_hi), (d_lo, d_hi)


def make_space(layout: SpaceLayout, *, K_bounds=(-0.2, 0.2), time_constant_bounds_s=(0.005, 0.3),
               delay_bounds_events=(0.0, 6.0), time_constant_s=0.05, delay_events=2.0,
               airflow_coeffs=_airflow.PAPER_AIRFLOW_COEFFS, airflow_speed_rpm=_airflow.PAPER_AIRFLOW_SPEED_RPM,
               dtype=None) -> Space:
    """Build a :class:`Space`, checking the bounds (one-line :class:`AfrjaxError`)."""
    k_lo, k_hi = check_bounds("K_bounds", K_bounds)
    if k_lo <= -1.0:
        raise AfrjaxError(f"K_bounds must lie above -1 (no air), got [{k_lo}, {k_hi}]")
    lower = [k_lo] * layout.n_cyl + [0.0] * (layout.n_taps - 1)
    upper = [k_hi] * layout.n_cyl + [1.0] * (layout.n_taps - 1)
    if layout.fit_sensor:
        (t_lo, t_hi), (d_lo, d_hi) = check_sensor_bounds(time_constant_bounds_s, delay_bounds_events)
        lower += [t_lo, d_lo]
        upper += [t_hi, d_hi]
    if not (float(time_constant_s) > 0 and float(delay_events) >= 0):
        raise AfrjaxError(f"the known sensor needs time_constant_s > 0 and delay_events >= 0, "
                          f"got {time_constant_s}, {delay_events}")
    # host arrays (no JAX program per field); they enter the programs as arguments
    f = lambda x: np.asarray(x, dtype=dtype if dtype is not None else jnp.result_type(float))
    return Space(f(lower), f(upper), f(time_constant_s), f(delay_events), f(airflow_coeffs),
                 f(airflow_speed_rpm), f(0.0))


def to_params(layout: SpaceLayout, space: Space, u) -> EventModelParams:
    """Map ``u`` (shape (D,), in the unit cube) to :class:`EventModelParams`; or a batch,
    ``u`` shape (B, D) with every field of ``space`` batched (leading axis B) to parameters
    with a leading axis B. numpy for host values, else JAX (:func:`afrjax._jax.array_module`)."""
    x = space.lower + u * (space.upper - space.lower)
    n, m = layout.n_cyl, layout.n_taps
    K = x[..., :n]
    c = taps_from_stick(x[..., n:n + m - 1])
    if layout.fit_sensor:
        T, d = x[..., n + m - 1], x[..., n + m]
    else:
        T, d = space.time_constant_s, space.delay_events
    return EventModelParams(K, c, T, d, space.airflow_coeffs, space.airflow_speed_rpm)


def from_params(layout: SpaceLayout, space: Space, params: EventModelParams):
    """Inverse of :func:`to_params` (clipped to the cube; numpy for host values, else JAX).
    **Returns:** ``u``, shape (D,)."""
    xp = array_module(space, params)
    parts = [params.K, stick_from_taps(params.c)]
    if layout.fit_sensor:
        parts += [xp.atleast_1d(params.time_constant_s), xp.atleast_1d(params.delay_events)]
    x = xp.concatenate([xp.asarray(p, space.lower.dtype) for p in parts])
    return xp.clip((x - space.lower) / (space.upper - space.lower), 0.0, 1.0)


def natural_vector(layout: SpaceLayout, params: EventModelParams):
    """``(K, c[, time_constant_s, delay_events])`` as one vector, shape (n_cyl + n_taps [+ 2],);
    or (B, ...) for batched parameters (leading axis B, as :func:`to_params` makes them).
    numpy for host values, else JAX."""
    xp = array_module(params)
    K = xp.asarray(params.K)
    parts = [K, xp.asarray(params.c)]
    if layout.fit_sensor:
        parts += [xp.asarray(params.time_constant_s)[..., None], xp.asarray(params.delay_events)[..., None]]
    return xp.concatenate(parts, axis=-1)
