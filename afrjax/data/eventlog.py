"""Event logs: one CSV row per exhaust event (design section 6).

Format: ``# key: value`` metadata lines, then a header row, then one row per event.
Required columns: ``event`` (consecutive from 0), ``cylinder`` (1..n_cyl, following one
firing order), ``speed_rpm``, the air path's load (``ivo_duration_deg``, the EMVT engine's
intake-valve open duration, or ``air_mg``, a conventional engine's ECU air-charge estimate
[mg per cylinder and cycle], common to all cylinders; see :func:`select_air_path`),
``fuel_mg``, ``afr_sensor``. Optional:
``set`` (steady-state set id, contiguous), ``time_s``, ``afr_cylinder`` (true A/F of the
exhausting cylinder, simulations only), ``sample_phase_deg`` (the sensor's sampling instant
after the event's exhaust BDC [deg CA], within ``(-720/n_cyl, 720/n_cyl)``; absent: 0, at
the BDC). More samples of the same event (a high-rate trace, several reads per event):
``afr_sensor_2``, ``sample_phase_deg_2``, ``afr_sensor_3``, ... in pairs, numbered from 2.
A log over several operating points (``scenario=operating-grid``): ``grid_point`` (the
point's index, its rows contiguous; :mod:`afrjax.workflows.grid`).

:func:`read_event_log` validates everything and raises a one-line
:class:`~afrjax.errors.AfrjaxError` naming the file, the line and the column. A missing
sensor sample (empty or ``nan``) is carried as NaN; a reading outside the sensor's physical
range (e.g. fuel cut-off) becomes a missing sample, with one warning that counts them.
"""
from __future__ import annotations

import math
import os
import warnings
from dataclasses import dataclass, field, replace
from typing import NamedTuple
from pathlib import Path

import numpy as np

from ..errors import AfrjaxError, AfrjaxWarning
from ..io import atomic_write_text
from .csvtable import csv_text, format_column, parse_number, read_csv_table

REQUIRED = ("event", "cylinder", "speed_rpm", "fuel_mg", "afr_sensor")
#: the load of each air path; a log has at least one (:func:`select_air_path`)
AIR_COLUMNS = {"emvt": "ivo_duration_deg", "charge": "air_mg"}
AIR_PATHS = ("auto", *AIR_COLUMNS)
OPTIONAL = ("set", "time_s", "afr_cylinder", "sample_phase_deg", "grid_point", *AIR_COLUMNS.values())
#: a relative change of the logged air charge beyond this is an input step (the ECU's
#: estimate follows the true charge's cycle-to-cycle scatter; a valve duration or fuel
#: command is exact, so any change of them is one)
CHARGE_STEP_TOLERANCE = 0.02
_INT_COLUMNS = ("event", "cylinder", "set", "grid_point")
_NAN_ALLOWED = ("afr_sensor", "afr_cylinder")


@dataclass(frozen=True)
class EventLog:
    """An event log in memory (numpy arrays, one entry per event).

    ``cylinder`` holds cylinder numbers (1-based) as in the file; :meth:`inputs` gives the
    model's 0-based :class:`~afrjax.plant.event_model.EventInputs`. The air path
    (:attr:`air_path`) is ``"emvt"`` where ``ivo_duration_deg`` is given, else ``"charge"``
    (``air_mg`` given); :func:`select_air_path` chooses one for a log with both.
    """

    event: np.ndarray
    cylinder: np.ndarray
    speed_rpm: np.ndarray
    ivo_duration_deg: np.ndarray | None
    fuel_mg: np.ndarray
    afr_sensor: np.ndarray
    firing_order: tuple[int, ...]
    set: np.ndarray | None = None
    time_s: np.ndarray | None = None
    afr_cylinder: np.ndarray | None = None
    sample_phase_deg: np.ndarray | None = None
    #: further samples of each event, shape (n_events, m - 1), and their phases [deg CA]
    extra_afr_sensor: np.ndarray | None = None
    extra_phase_deg: np.ndarray | None = None
    #: the ECU's air charge [mg per cylinder and cycle], common to all cylinders (charge path)
    air_mg: np.ndarray | None = None
    meta: dict[str, str] = field(default_factory=dict)
    source: str = "<memory>"
    #: the operating point of each row in a grid log (contiguous ids), else None
    grid_point: np.ndarray | None = None

    @property
    def n_events(self) -> int:
        return int(self.event.shape[0])

    @property
    def n_cyl(self) -> int:
        return len(self.firing_order)

    @property
    def air_path(self) -> str:
        """``"emvt"`` (the valve durations give the charge) or ``"charge"`` (``air_mg``)."""
        return "emvt" if self.ivo_duration_deg is not None else "charge"

    @property
    def load(self) -> np.ndarray:
        """The air path's load column, shape (n_events,): ``ivo_duration_deg`` or ``air_mg``."""
        return np.asarray(self.ivo_duration_deg if self.air_path == "emvt" else self.air_mg, dtype=float)

    @property
    def load_step_tolerance(self) -> float:
        """The relative change of :attr:`load` that counts as an input step."""
        return 1e-9 if self.air_path == "emvt" else CHARGE_STEP_TOLERANCE

    def inputs(self, dtype=None):
        """The model inputs as :class:`~afrjax.plant.event_model.EventInputs` (jax arrays),
        on the log's air path (the other load column is left out)."""
        import jax.numpy as jnp

        from ..plant.event_model import EventInputs

        f = lambda x: jnp.asarray(x, dtype=dtype if dtype is not None else jnp.result_type(float))
        emvt = self.air_path == "emvt"
        return EventInputs(jnp.asarray(self.cylinder - 1, dtype=jnp.int32), f(self.ivo_duration_deg) if emvt else None,
                           f(self.fuel_mg), f(self.speed_rpm), None if emvt else f(self.air_mg))

    def phase_deg(self) -> np.ndarray:
        """The sampling instant of each event [deg CA after its exhaust BDC] (0 where the
        log does not say)."""
        if self.sample_phase_deg is None:
            return np.zeros(self.n_events)
        return np.asarray(self.sample_phase_deg, dtype=float)

    @property
    def samples_per_event(self) -> int:
        return 1 if self.extra_afr_sensor is None else 1 + int(np.shape(self.extra_afr_sensor)[1])

    def operating_point(self) -> dict[str, list[float]]:
        """The ranges ``[low, high]`` of ``speed_rpm``, the load (``ivo_duration_deg`` or
        ``air_mg``, by the air path) and ``sample_phase_deg`` over the log (what a params
        file says it was identified on)."""
        rng = lambda x: [float(np.min(x)), float(np.max(x))]
        return {"speed_rpm": rng(self.speed_rpm), AIR_COLUMNS[self.air_path]: rng(self.load),
                "sample_phase_deg": rng(self.phase_deg())}

    def with_sensor(self, afr_sensor) -> "EventLog":
        return replace(self, afr_sensor=np.asarray(afr_sensor, dtype=float))

    def slice(self, start: int, stop: int) -> "EventLog":
        """Events ``start..stop-1``, renumbered from 0 (``start`` must be a cycle boundary)."""
        if start % self.n_cyl:
            raise AfrjaxError(f"a slice must start on a cycle boundary, got event {start}")
        cut = lambda x: None if x is None else np.asarray(x)[start:stop]
        return replace(self, event=np.arange(len(self.event[start:stop])),
                       cylinder=self.cylinder[start:stop], speed_rpm=cut(self.speed_rpm),
                       ivo_duration_deg=cut(self.ivo_duration_deg), air_mg=cut(self.air_mg), fuel_mg=cut(self.fuel_mg),
                       afr_sensor=cut(self.afr_sensor), set=cut(self.set), time_s=cut(self.time_s),
                       afr_cylinder=cut(self.afr_cylinder), sample_phase_deg=cut(self.sample_phase_deg),
                       extra_afr_sensor=cut(self.extra_afr_sensor), extra_phase_deg=cut(self.extra_phase_deg),
                       grid_point=cut(self.grid_point))


class LogSpec(NamedTuple):
    """The engine and sensor a log is read for (what :func:`validate_event_arrays` checks).

    **Fields:** ``firing_order`` (cylinder numbers, 1-based; ``n_cyl`` is its length);
    ``stoich_afr`` (lambda channels -> A/F); ``ivo_range_deg``: the air-flow fit's valid
    durations; ``afr_range``: the sensor's physical range.
    """

    firing_order: tuple[int, ...]
    stoich_afr: float = 14.7
    ivo_range_deg: tuple[float, float] = (120.0, 260.0)
    afr_range: tuple[float, float] = (5.0, 30.0)
    #: ``engine.air_path``: "auto", "emvt" or "charge" (:func:`select_air_path`)
    air_path: str = "auto"

    @property
    def n_cyl(self) -> int:
        return len(self.firing_order)


def select_air_path(log: EventLog, air_path: str = "auto") -> EventLog:
    """The log on the air path ``air_path``: ``"emvt"`` (the valve durations and the air-flow
    cubic give the charge), ``"charge"`` (the logged ``air_mg``; a log with both columns
    then drops ``ivo_duration_deg``), or ``"auto"``: by the log's columns (the valve
    durations where given). **Raises:** :class:`AfrjaxError` (one line) where the log lacks
    the path's column."""
    if air_path not in AIR_PATHS:
        raise AfrjaxError(f"engine.air_path must be one of {', '.join(AIR_PATHS)}, got {air_path!r}")
    if air_path == "auto":
        return log
    col = AIR_COLUMNS[air_path]
    if getattr(log, col) is None:
        raise AfrjaxError(f"{log.source}: engine.air_path={air_path} needs a column {col!r}; the log has "
                          f"{AIR_COLUMNS[log.air_path]!r} (set engine.air_path=auto or {log.air_path})")
    return replace(log, ivo_duration_deg=None) if air_path == "charge" else log


def format_firing_order(firing_order) -> str:
    return "-".join(str(int(c)) for c in firing_order)


def parse_firing_order(text: str) -> tuple[int, ...]:
    parts = [p for p in text.replace(",", "-").replace(" ", "-").split("-") if p]
    try:
        fo = tuple(int(p) for p in parts)
    except ValueError:
        raise AfrjaxError(f"firing order {text!r} is not a list of cylinder numbers") from None
    if sorted(fo) != list(range(1, len(fo) + 1)):
        raise AfrjaxError(f"firing order {text!r} is not a permutation of 1..{len(fo)}")
    return fo


def event_log_to_csv(log: EventLog, meta: dict[str, str] | None = None) -> str:
    """The CSV text of an event log (metadata comments, header, rows)."""
    meta = {**log.meta, **(meta or {}), "firing_order": format_firing_order(log.firing_order)}
    cols: list[tuple[str, np.ndarray, bool]] = [
        ("event", log.event, True), ("cylinder", log.cylinder, True)]
    if log.grid_point is not None:
        cols.append(("grid_point", log.grid_point, True))
    if log.set is not None:
        cols.append(("set", log.set, True))
    if log.time_s is not None:
        cols.append(("time_s", log.time_s, False))
    cols.append(("speed_rpm", log.speed_rpm, False))
    cols += [(c, getattr(log, c), False) for c in AIR_COLUMNS.values() if getattr(log, c) is not None]
    cols += [("fuel_mg", log.fuel_mg, False), ("afr_sensor", log.afr_sensor, False)]
    if log.afr_cylinder is not None:
        cols.append(("afr_cylinder", log.afr_cylinder, False))
    if log.sample_phase_deg is not None:
        cols.append(("sample_phase_deg", log.sample_phase_deg, False))
    for j in range(log.samples_per_event - 1):
        cols += [(f"afr_sensor_{j + 2}", log.extra_afr_sensor[:, j], False),
                 (f"sample_phase_deg_{j + 2}", log.extra_phase_deg[:, j], False)]
    columns = [format_column(arr, integer=is_int) for _, arr, is_int in cols]
    return csv_text([c[0] for c in cols], zip(*columns), meta)


def write_event_log(log: EventLog, path: str | os.PathLike, *, force: bool = False,
                    meta: dict[str, str] | None = None) -> Path:
    """Write ``log`` as CSV; refuses to overwrite an existing file unless ``force``."""
    return atomic_write_text(path, event_log_to_csv(log, meta), force)


def read_event_log(path: str | os.PathLike, *, firing_order=None,
                   ivo_range_deg: tuple[float, float] = (120.0, 260.0),
                   afr_range: tuple[float, float] = (5.0, 30.0)) -> EventLog:
    """Read and validate an event-log CSV.

    **Arguments:** ``firing_order``: expected order (e.g. ``(1, 3, 4, 2)``); default: the
    file's ``# firing_order:`` metadata, else inferred from the first cycle;
    ``ivo_range_deg``: the air-flow fit's valid durations; ``afr_range``: the sensor's
    physical range, readings outside become NaN.

    **Returns:** :class:`EventLog`. **Raises:** :class:`AfrjaxError` (one line).
    """
    table = read_csv_table(path)
    name, header = table.name, table.header
    missing = [c for c in REQUIRED if c not in header]
    if missing:
        raise AfrjaxError(f"{name}, line {table.header_line}: missing column {missing[0]!r} "
                          f"(required: {', '.join(REQUIRED)}, and ivo_duration_deg or air_mg)")
    if not any(c in header for c in AIR_COLUMNS.values()):
        raise AfrjaxError(f"{name}, line {table.header_line}: missing the load: a column 'ivo_duration_deg' "
                          f"(EMVT valve duration [deg CA]) or 'air_mg' (ECU air charge [mg per cylinder and cycle])")
    extra, j = [], 2
    while f"afr_sensor_{j}" in header:
        if f"sample_phase_deg_{j}" not in header:
            raise AfrjaxError(f"{name}, line {table.header_line}: column 'afr_sensor_{j}' needs its "
                              f"'sample_phase_deg_{j}'")
        extra += [f"afr_sensor_{j}", f"sample_phase_deg_{j}"]
        j += 1
    present = [c for c in REQUIRED + OPTIONAL if c in header] + extra
    arrays: dict[str, np.ndarray] = {}
    by_column = dict(zip(table.header, zip(*(r for _, r in table.rows))))  # the cells, column-wise
    for col in present:
        vals = _parse_column_fast(by_column[col], col)
        if vals is not None:
            arrays[col] = vals
            continue
        vals = np.empty(len(table.rows))  # cell by cell: the first bad cell's one-line error
        for n, (line_no, cell) in enumerate(table.column(col)):
            if cell == "" and _nan_allowed(col):
                vals[n] = math.nan
                continue
            v = parse_number(cell, name, line_no, col)
            if math.isnan(v) and not _nan_allowed(col):
                raise AfrjaxError(f"{name}, line {line_no}, column {col!r}: NaN in an input column")
            if math.isinf(v):
                raise AfrjaxError(f"{name}, line {line_no}, column {col!r}: infinite value")
            if col in _INT_COLUMNS and v != int(v):
                raise AfrjaxError(f"{name}, line {line_no}, column {col!r}: {cell!r} is not an integer")
            vals[n] = v
        arrays[col] = vals

    labels = [f"line {ln}" for ln, _ in table.rows]
    return validate_event_arrays(arrays, name, labels, firing_order=firing_order, meta=table.meta,
                                 ivo_range_deg=ivo_range_deg, afr_range=afr_range)


def _nan_allowed(col: str) -> bool:
    """A column whose cells may be empty or NaN (a missing reading)."""
    return col in _NAN_ALLOWED or col.startswith("afr_sensor_")


def _parse_column_fast(cells, col: str) -> np.ndarray | None:
    """A column's cells (strings, as in the file) as floats in one numpy conversion, or None
    where any cell would get an error from the cell-by-cell reading (which then names it):
    not a number, NaN in an input column, infinite, or not an integer in an integer column.
    The values are those of ``float(cell)``."""
    nan_ok = _nan_allowed(col)
    texts = [("nan" if not c.strip() else c) for c in cells] if nan_ok else cells
    try:
        vals = np.array(texts, dtype=float)
    except ValueError:
        return None
    if (not nan_ok and np.isnan(vals).any()) or np.isinf(vals).any():
        return None
    if col in _INT_COLUMNS and np.any(vals != np.trunc(vals)):
        return None
    return vals


def validate_event_arrays(arrays: dict[str, np.ndarray], name: str, labels: list[str], *,
                          firing_order=None, meta: dict[str, str] | None = None,
                          ivo_range_deg: tuple[float, float] = (120.0, 260.0),
                          afr_range: tuple[float, float] = (5.0, 30.0)) -> EventLog:
    """Check event-log columns (numpy arrays by column name) and build the :class:`EventLog`.

    ``labels[i]`` says where row ``i`` came from (``"line 12"``, ``"event at t = 1.2 s"``);
    errors read ``"{name}, {label}, column 'x': ..."``.
    """
    meta = dict(meta or {})
    for col in REQUIRED[:-1] + ("set", "time_s", "sample_phase_deg", "grid_point", *AIR_COLUMNS.values()):
        if col in arrays and np.isnan(arrays[col]).any():
            r = int(np.argmax(np.isnan(arrays[col])))
            raise AfrjaxError(f"{name}, {labels[r]}, column {col!r}: NaN in an input column")

    def fail(row: int, col: str, msg: str):
        raise AfrjaxError(f"{name}, {labels[row]}, column {col!r}: {msg}")

    event = arrays["event"].astype(int)
    bad = np.nonzero(event != np.arange(len(event)))[0]
    if bad.size:
        r = int(bad[0])
        fail(r, "event", f"events must be consecutive from 0: expected {r}, got {event[r]}")
    cyl = arrays["cylinder"].astype(int)
    if firing_order is None and "firing_order" in meta:
        firing_order = parse_firing_order(meta["firing_order"])
    if firing_order is None:
        n_cyl = max(int(cyl.max()), 2)
        firing_order = tuple(int(c) for c in cyl[:n_cyl])
        if len(cyl) < n_cyl or sorted(firing_order) != list(range(1, n_cyl + 1)):
            raise AfrjaxError(f"{name}: cannot infer the firing order from the first cycle "
                              f"{[int(c) for c in cyl[:n_cyl]]}; give it as '# firing_order: 1-3-4-2'")
    firing_order = tuple(int(c) for c in firing_order)
    n_cyl = len(firing_order)
    out = np.nonzero((cyl < 1) | (cyl > n_cyl))[0]
    if out.size:
        fail(int(out[0]), "cylinder", f"cylinder {cyl[out[0]]} outside 1..{n_cyl}")
    offset = firing_order.index(int(cyl[0]))
    expected = np.asarray(firing_order)[(np.arange(len(cyl)) + offset) % n_cyl]
    bad = np.nonzero(cyl != expected)[0]
    if bad.size:
        r = int(bad[0])
        fail(r, "cylinder", f"cylinder {cyl[r]} breaks the firing order "
             f"{format_firing_order(firing_order)} (expected {expected[r]})")
    for col in ("speed_rpm", "fuel_mg") + (("air_mg",) if "air_mg" in arrays else ()):
        nonpos = np.nonzero(arrays[col] <= 0)[0]
        if nonpos.size:
            fail(int(nonpos[0]), col, f"must be positive, got {arrays[col][nonpos[0]]:g}")
    if "ivo_duration_deg" not in arrays and "air_mg" not in arrays:
        raise AfrjaxError(f"{name}: no load: give the valve durations (ivo_duration_deg) or the air charge (air_mg)")
    lo, hi = ivo_range_deg
    ivo = arrays.get("ivo_duration_deg")
    out = np.nonzero((ivo < lo) | (ivo > hi))[0] if ivo is not None else []
    if len(out):
        fail(int(out[0]), "ivo_duration_deg",
             f"{ivo[out[0]]:g} deg CA lies outside the air-flow fit's range [{lo:g}, {hi:g}]")
    phase = arrays.get("sample_phase_deg")
    m = 2
    while f"afr_sensor_{m}" in arrays:
        m += 1
    ev = 720.0 / n_cyl
    for col in ["sample_phase_deg"] * (phase is not None) + [f"sample_phase_deg_{j}" for j in range(2, m)]:
        ph = arrays[col]
        out = np.nonzero(~((-ev < ph) & (ph < ev)))[0]
        if out.size:
            fail(int(out[0]), col, f"{ph[out[0]]:g} deg CA lies outside ({-ev:g}, {ev:g})")
    extra_y = extra_ph = None
    if m > 2:
        extra_y = np.stack([arrays[f"afr_sensor_{j}"] for j in range(2, m)], axis=1)
        extra_ph = np.stack([arrays[f"sample_phase_deg_{j}"] for j in range(2, m)], axis=1)
        amin, amax = afr_range
        extra_y = np.where((extra_y < amin) | (extra_y > amax), math.nan, extra_y)
    ids = {}
    for col in ("set", "grid_point"):
        if col not in arrays:
            continue
        ids[col] = arrays[col].astype(int)
        change = np.nonzero(np.diff(ids[col]))[0] + 1
        starts = np.concatenate([[0], change])
        seen: set[int] = set()
        for s in starts:
            if ids[col][s] in seen:
                fail(int(s), col, f"rows of {col} {ids[col][s]} are not contiguous")
            seen.add(int(ids[col][s]))
    if "grid_point" in ids and ids["grid_point"].min() < 0:
        fail(int(np.argmin(ids["grid_point"])), "grid_point", "must be a non-negative point index")
    set_ids = ids.get("set")
    sensor = arrays["afr_sensor"].copy()
    amin, amax = afr_range
    outside = np.nonzero(~np.isnan(sensor) & ((sensor < amin) | (sensor > amax)))[0]
    if outside.size:
        warnings.warn(f"{name}: {outside.size} afr_sensor reading(s) outside [{amin:g}, {amax:g}] "
                      f"(first at {labels[outside[0]]}) treated as missing samples",
                      AfrjaxWarning, stacklevel=2)
        sensor[outside] = math.nan
    return EventLog(event=event, cylinder=cyl, speed_rpm=arrays["speed_rpm"],
                    ivo_duration_deg=ivo, air_mg=arrays.get("air_mg"), fuel_mg=arrays["fuel_mg"], afr_sensor=sensor,
                    firing_order=firing_order, set=set_ids, time_s=arrays.get("time_s"),
                    afr_cylinder=arrays.get("afr_cylinder"), sample_phase_deg=phase,
                    extra_afr_sensor=extra_y, extra_phase_deg=extra_ph, meta=meta, source=name,
                    grid_point=ids.get("grid_point"))


def check_cylinders(log: EventLog, n_cyl: int) -> None:
    """Check that a log fits an engine of ``n_cyl`` cylinders."""
    if log.n_cyl != n_cyl:
        raise AfrjaxError(f"{log.source}: the log has {log.n_cyl} cylinders, the config "
                          f"engine.n_cyl={n_cyl}")


def check_events(log: EventLog, min_events: int, what: str) -> None:
    """Check that a log has at least ``min_events`` events for ``what`` (e.g. ``"RLS"``)."""
    if log.n_events < min_events:
        raise AfrjaxError(f"{log.source}: too few events for {what} ({log.n_events}; need at least "
                          f"{min_events})")
