"""Parameter maps over the operating range: speed x load (issue 17).

A :class:`ParamsMap` is a grid of :class:`~afrjax.paramsfile.IdentifiedParams`, one per
(speed, load) point, with the same number of taps and cylinders at every point. The load is
named by ``load_key``: ``"ivo_duration_deg"`` (the EMVT engine: a cycle's mean intake-valve
open duration [deg CA]) or ``"air_mg"`` (an engine whose log gives the air charge [mg per
cylinder and cycle]).

:func:`interpolate` gives the parameters at any (speed, load), per event: bilinear between
the four surrounding grid points, clamped at the edges (with a mask of what was outside).
Bilinear weights are non-negative and sum to one, so interpolated taps still sum to one.

The file format (version 3) is a single-point file (:mod:`afrjax.paramsfile`) whose top-level
keys hold the grid point nearest the map's centre, so that a reader that knows only single
points reads a sensible one, plus a ``map`` entry::

    {"format_version": 3, "c": [...], "K": [...], ...,          # the central point
     "map": {"axes": {"speed_rpm": [s1, ...], "<load_key>": [l1, ...]},
             "points": [[{point at s1, l1}, {point at s1, l2}, ...], ...]}}

each point a complete single-point mapping (``c``, ``K``, ``time_constant_s``, ``delay_s``,
``discretisation``, its ``std_errors``, ``fitness``, ...). Plain JSON: other tools read it.
"""
from __future__ import annotations

import math
import os
from dataclasses import dataclass, field
from typing import Any, NamedTuple

import numpy as np

from .errors import AfrjaxError
from .io import read_json, write_json
from .paramsfile import IdentifiedParams, params_from_dict, params_to_dict

#: the version of a file that carries a map
MAP_FORMAT_VERSION = 3
#: the loads a map may be over, with their units (what messages print after a load)
LOAD_UNITS = {"ivo_duration_deg": "deg", "air_mg": "mg"}
LOAD_KEYS = tuple(LOAD_UNITS)


@dataclass(frozen=True)
class ParamsMap:
    """Parameters on a speed x load grid.

    ``speed_rpm``: (n_speed,) strictly increasing; ``load``: (n_load,) strictly increasing, in
    the unit of ``load_key``; ``points[i][j]``: the parameters at ``speed_rpm[i]``, ``load[j]``
    (every point with ``delay_s``, the same number of taps and of cylinders)."""

    speed_rpm: np.ndarray
    load: np.ndarray
    load_key: str
    points: tuple[tuple[IdentifiedParams, ...], ...]
    extra: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self):
        check_map(self)

    @property
    def shape(self) -> tuple[int, int]:
        return len(self.speed_rpm), len(self.load)

    @property
    def n_cyl(self) -> int:
        return len(self.points[0][0].K)

    def stacked(self) -> "MapArrays":
        """The grid's parameters as arrays with leading axes (n_speed, n_load)."""
        def grid(f):
            return np.stack([np.stack([np.asarray(f(p), dtype=float) for p in row]) for row in self.points])

        return MapArrays(c=grid(lambda p: p.c), K=grid(lambda p: p.K),
                         time_constant_s=grid(lambda p: p.time_constant_s),
                         delay_s=grid(lambda p: p.delay_s))

    def central(self) -> IdentifiedParams:
        """The grid point nearest the map's centre (in grid-index units)."""
        i, j = (len(self.speed_rpm) - 1) // 2, (len(self.load) - 1) // 2
        return self.points[i][j]

    @property
    def ranges(self) -> dict[str, list[float]]:
        """``{"speed_rpm": [lo, hi], load_key: [lo, hi]}``: where the map holds data."""
        return {"speed_rpm": [float(self.speed_rpm[0]), float(self.speed_rpm[-1])],
                self.load_key: [float(self.load[0]), float(self.load[-1])]}


class MapArrays(NamedTuple):
    """Parameters as arrays: leading axes (n_speed, n_load) on the grid, or (n_events,) per
    event after :func:`interpolate`. ``c``: (..., n_taps); ``K``: (..., n_cyl);
    ``time_constant_s``, ``delay_s``: (...)."""

    c: np.ndarray
    K: np.ndarray
    time_constant_s: np.ndarray
    delay_s: np.ndarray


class Interpolated(NamedTuple):
    """:func:`interpolate`'s answer: the parameters per query point, and which query points
    lay outside the map (and were clamped to its edge)."""

    params: MapArrays
    outside: np.ndarray  # (n,) bool


def check_map(m: ParamsMap) -> None:
    """One-line :class:`AfrjaxError` for a map that is not a proper grid."""
    s = np.asarray(m.speed_rpm, dtype=float)
    ld = np.asarray(m.load, dtype=float)
    if m.load_key not in LOAD_KEYS:
        raise AfrjaxError(f"map: load {m.load_key!r} is not one of {', '.join(LOAD_KEYS)}")
    for name, ax in (("speed_rpm", s), (m.load_key, ld)):
        if ax.ndim != 1 or len(ax) < 1 or not np.all(np.isfinite(ax)) or np.any(np.diff(ax) <= 0):
            raise AfrjaxError(f"map: axis {name!r} must be a non-empty, strictly increasing list of numbers")
    if len(m.points) != len(s) or any(len(row) != len(ld) for row in m.points):
        raise AfrjaxError(f"map: 'points' must be {len(s)} rows (speeds) of {len(ld)} points (loads)")
    first = m.points[0][0]
    for row in m.points:
        for p in row:
            if p.delay_s is None:
                raise AfrjaxError("map: every point needs 'delay_s' (a version-1 point has a delay in events only)")
            if len(p.c) != len(first.c) or len(p.K) != len(first.K):
                raise AfrjaxError("map: every point must have the same number of taps and of cylinders")


def _axis_weights(axis: np.ndarray, x: np.ndarray):
    """Lower index, weight of the upper neighbour, and outside mask, clamped (numpy)."""
    n = len(axis)
    xc = np.clip(x, axis[0], axis[-1])
    outside = (x < axis[0]) | (x > axis[-1])
    if n == 1:
        return np.zeros(x.shape, dtype=int), np.zeros(x.shape), outside
    i = np.clip(np.searchsorted(axis, xc, side="right") - 1, 0, n - 2)
    w = (xc - axis[i]) / (axis[i + 1] - axis[i])
    return i, w, outside


def interpolate(m: ParamsMap, speed_rpm, load) -> Interpolated:
    """The map's parameters at each (speed, load) query (broadcast to (n,)): bilinear between
    the surrounding grid points, clamped at the map's edges (``outside`` says where)."""
    grid = m.stacked()
    blended, outside = interpolate_values(m, tuple(grid), speed_rpm, load)
    return Interpolated(MapArrays(*blended), outside)


def corner_weights(m: ParamsMap, speed_rpm, load):
    """:func:`interpolate`'s bilinear corners and weights at each query.

    **Arguments:** ``speed_rpm``, ``load``: the queries (broadcast to (n,)). **Returns:**
    ``(corners, weights, outside)``: four ``(speed index, load index)`` pairs of int arrays
    (n,), the four weights (n,) (summing to 1; clamped at the map's edges) and the (n,) mask
    of queries outside the map."""
    s, ld = np.broadcast_arrays(np.atleast_1d(np.asarray(speed_rpm, dtype=float)),
                                np.atleast_1d(np.asarray(load, dtype=float)))
    i, a, out_s = _axis_weights(np.asarray(m.speed_rpm, dtype=float), s)
    j, b, out_l = _axis_weights(np.asarray(m.load, dtype=float), ld)
    i1 = np.minimum(i + 1, len(m.speed_rpm) - 1)
    j1 = np.minimum(j + 1, len(m.load) - 1)
    corners = ((i, j), (i, j1), (i1, j), (i1, j1))
    weights = ((1 - a) * (1 - b), (1 - a) * b, a * (1 - b), a * b)
    return corners, weights, out_s | out_l


def interpolate_values(m: ParamsMap, values, speed_rpm, load):
    """Blend any arrays tabulated on the map's grid with :func:`interpolate`'s weights.

    **Arguments:** ``values``: one array of shape (n_speed, n_load, ...) or a tuple of them
    (e.g. steady-state gains per grid point); ``speed_rpm``, ``load``: the queries
    (broadcast to (n,)). **Returns:** ``(blended, outside)``: each array at the queries,
    shape (n, ...) (a tuple where ``values`` is one), and the (n,) mask of queries outside
    the map (clamped to its edge)."""
    corners, weights, outside = corner_weights(m, speed_rpm, load)

    def blend(g):
        g = np.asarray(g)
        extra = (slice(None),) + (None,) * (g.ndim - 2)
        return sum(w[extra] * g[ci, cj] for (ci, cj), w in zip(corners, weights))

    blended = tuple(blend(g) for g in values) if isinstance(values, tuple) else blend(values)
    return blended, outside


def map_to_dict(m: ParamsMap) -> dict:
    """The version-3 mapping (central point at the top level, the grid under ``map``)."""
    out = params_to_dict(m.central())
    out["format_version"] = MAP_FORMAT_VERSION
    out["operating_point"] = m.ranges
    out["map"] = {"axes": {"speed_rpm": [float(x) for x in m.speed_rpm],
                           m.load_key: [float(x) for x in m.load]},
                  "points": [[params_to_dict(p) for p in row] for row in m.points], **m.extra}
    return out


def map_from_dict(obj: dict, *, n_cyl: int | None = None, where: str = "params",
                  max_delay_events: int | None = None) -> ParamsMap:
    """Validate a version-3 mapping's ``map`` entry (each point as a single-point file)."""
    mp = obj.get("map")
    if not isinstance(mp, dict) or not isinstance(mp.get("axes"), dict) or "points" not in mp:
        raise AfrjaxError(f"{where}: 'map' must hold 'axes' and 'points'")
    axes = mp["axes"]
    if "speed_rpm" not in axes or len(axes) != 2:
        raise AfrjaxError(f"{where}: map 'axes' must be 'speed_rpm' and one load ({', '.join(LOAD_KEYS)})")
    load_key = next(k for k in axes if k != "speed_rpm")
    for k in ("speed_rpm", load_key):
        v = axes[k]
        if not isinstance(v, list) or not all(isinstance(x, (int, float)) and not isinstance(x, bool)
                                              and math.isfinite(x) for x in v):
            raise AfrjaxError(f"{where}: map axis {k!r} must be a list of numbers")
    rows = mp["points"]
    if not isinstance(rows, list) or not all(isinstance(r, list) and all(isinstance(p, dict) for p in r) for r in rows):
        raise AfrjaxError(f"{where}: map 'points' must be a list (speeds) of lists (loads) of parameter objects")
    points = tuple(tuple(params_from_dict(p, n_cyl=n_cyl, where=f"{where}: map point [{i}][{j}]",
                                         max_delay_events=max_delay_events)
                         for j, p in enumerate(r)) for i, r in enumerate(rows))
    extra = {k: v for k, v in mp.items() if k not in ("axes", "points")}
    try:
        return ParamsMap(np.asarray(axes["speed_rpm"], dtype=float), np.asarray(axes[load_key], dtype=float),
                         load_key, points, extra)
    except AfrjaxError as exc:
        raise AfrjaxError(f"{where}: {exc}") from None


def single_point_map(p: IdentifiedParams, *, speed_rpm: float, load: float,
                     load_key: str = "ivo_duration_deg") -> ParamsMap:
    """A 1 x 1 map: the same parameters everywhere (every query is clamped to the point)."""
    return ParamsMap(np.array([float(speed_rpm)]), np.array([float(load)]), load_key, ((p,),))


def read_params_or_map(path: str | os.PathLike, *, n_cyl: int | None = None,
                       max_delay_events: int | None = None) -> IdentifiedParams | ParamsMap:
    """A params file: a :class:`ParamsMap` where it carries ``map``, else the single point."""
    obj = read_json(path)
    if "map" in obj:
        return map_from_dict(obj, n_cyl=n_cyl, where=str(path), max_delay_events=max_delay_events)
    return params_from_dict(obj, n_cyl=n_cyl, where=str(path), max_delay_events=max_delay_events)


def write_map(path: str | os.PathLike, m: ParamsMap, *, force: bool = False):
    """Write a version-3 map file (refuses to overwrite unless ``force``)."""
    return write_json(path, map_to_dict(m), force)
