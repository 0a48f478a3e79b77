"""Air-flow bench files (the paper's Figs. 3-4) and the fitted air-flow file they give.

A **bench file** is a CSV with optional ``# key: value`` lines (``# speed_rpm: 1600`` sets the
bench's speed), a header row and one row per valve duration, all cylinders at the same
duration:

- ``ivo_duration_deg``: the intake-valve open duration [deg CA] (required);
- ``mdot_kg_h``: the engine's air mass flow [kg/h], or ``air_mg``: the air trapped per
  cylinder and cycle [mg] (converted with ``Kbar``, :func:`afrjax.plant.airflow.kbar_mg_per_kg_h`);
  ``mdot_kg_h`` wins when both are there;
- ``air_mg_cyl1 .. air_mg_cylN`` (optional): per-cylinder trapped air, from which the
  bench's per-cylinder charge deviations ``K_i = air_i / mean(air) - 1`` are reported.

Other columns are ignored. An **air-flow file** (``afrjax fit-airflow --out AIRFLOW.json``)
holds ``airflow_coeffs`` (the cubic [kg/h], highest power first), ``airflow_speed_rpm``,
``airflow_range_deg`` (the bench's duration range), ``max_rel_error`` and the points;
``afrjax identify --airflow AIRFLOW.json`` uses it as ``engine.airflow_*``.
"""
from __future__ import annotations

import math
import os
from typing import NamedTuple

import numpy as np

from ..errors import AfrjaxError
from ..io import read_json, write_json
from .csvtable import parse_number, read_csv_table
from ..plant.airflow import kbar_mg_per_kg_h


class BenchPoints(NamedTuple):
    """A bench test. **Fields:** ``durations_deg``, ``flow_kg_h``: shape (n,);
    ``speed_rpm``; ``K_cyl``: shape (n, n_cyl) per-cylinder charge deviations or None;
    ``flow_column``: which column gave the flow; ``source``."""

    durations_deg: np.ndarray
    flow_kg_h: np.ndarray
    speed_rpm: float
    K_cyl: np.ndarray | None
    flow_column: str
    source: str


def read_bench(path: str | os.PathLike, *, speed_rpm: float | None = None, n_cyl: int = 4) -> BenchPoints:
    """Read and check a bench file (module docstring).

    **Arguments:** ``speed_rpm``: the bench's speed when the file has no ``# speed_rpm:``
    line (the file's wins). **Raises:** :class:`AfrjaxError` (one line).
    """
    table = read_csv_table(path)
    name, meta, header = table.name, table.meta, table.header
    if "ivo_duration_deg" not in header:
        raise AfrjaxError(f"{name}: missing column 'ivo_duration_deg'")
    flow_col = "mdot_kg_h" if "mdot_kg_h" in header else "air_mg" if "air_mg" in header else None
    if flow_col is None:
        raise AfrjaxError(f"{name}: missing the air flow: a column 'mdot_kg_h' [kg/h] or 'air_mg' [mg per cylinder and cycle]")
    if "speed_rpm" in meta:
        try:
            speed_rpm = float(meta["speed_rpm"])
        except ValueError:
            raise AfrjaxError(f"{name}: '# speed_rpm: {meta['speed_rpm']}' is not a number") from None
    if speed_rpm is None or not math.isfinite(speed_rpm) or speed_rpm <= 0:
        raise AfrjaxError(f"{name}: no valid bench speed (a '# speed_rpm:' line or engine.speed_rpm)")
    cyl_cols = [f"air_mg_cyl{i}" for i in range(1, n_cyl + 1)]
    has_cyl = all(c in header for c in cyl_cols)
    wanted = ["ivo_duration_deg", flow_col] + (cyl_cols if has_cyl else [])
    values = np.empty((len(table.rows), len(wanted)))
    for j, col in enumerate(wanted):
        for r, (line_no, cell) in enumerate(table.column(col)):
            values[r, j] = parse_number(cell, name, line_no, col)
            if not math.isfinite(values[r, j]):
                raise AfrjaxError(f"{name}, line {line_no}, column {col!r}: not finite")
    d, flow = values[:, 0], values[:, 1]
    if len(np.unique(d)) < 4:
        raise AfrjaxError(f"{name}: a cubic needs at least 4 distinct valve durations, got {len(np.unique(d))}")
    if np.any(flow <= 0):
        raise AfrjaxError(f"{name}: column {flow_col!r} must be positive")
    if flow_col == "air_mg":
        flow = flow / float(kbar_mg_per_kg_h(speed_rpm, n_cyl))
    K_cyl = None
    if has_cyl:
        air = values[:, 2:]
        K_cyl = air / air.mean(axis=1, keepdims=True) - 1.0
    return BenchPoints(d, flow, float(speed_rpm), K_cyl, flow_col, name)


AIRFLOW_KEYS = ("airflow_coeffs", "airflow_speed_rpm", "airflow_range_deg")


def write_airflow_file(path, fit: dict, *, force: bool = False):
    """Write AIRFLOW.json (refuses to overwrite unless ``force``)."""
    return write_json(path, fit, force)


def read_airflow_file(path: str | os.PathLike) -> dict:
    """Read and check AIRFLOW.json. **Returns:** the mapping (``AIRFLOW_KEYS`` checked)."""
    obj = read_json(path)
    name = str(path)
    for key in AIRFLOW_KEYS:
        if key not in obj:
            raise AfrjaxError(f"{name}: missing key {key!r} (write it with afrjax fit-airflow)")
    c = obj["airflow_coeffs"]
    if (not isinstance(c, list) or len(c) != 4
            or not all(isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x) for x in c)):
        raise AfrjaxError(f"{name}: 'airflow_coeffs' must be a list of 4 finite numbers")
    s = obj["airflow_speed_rpm"]
    if not isinstance(s, (int, float)) or isinstance(s, bool) or not math.isfinite(s) or s <= 0:
        raise AfrjaxError(f"{name}: 'airflow_speed_rpm' must be a positive number")
    r = obj["airflow_range_deg"]
    if (not isinstance(r, list) or len(r) != 2 or not all(isinstance(x, (int, float)) for x in r)
            or not r[0] < r[1]):
        raise AfrjaxError(f"{name}: 'airflow_range_deg' must be [low, high] with low < high")
    return obj


def airflow_overrides(obj: dict) -> list[str]:
    """The ``engine.airflow_coeffs`` / ``airflow_speed_rpm`` overrides of an air-flow file's
    mapping (``engine.airflow_range_deg`` stays: it also bounds the experiments' settings)."""
    coeffs = "[" + ",".join(repr(float(x)) for x in obj["airflow_coeffs"]) + "]"
    return [f"engine.airflow_coeffs={coeffs}",
            f"engine.airflow_speed_rpm={float(obj['airflow_speed_rpm'])!r}"]
