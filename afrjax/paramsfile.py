"""Identified-parameter files (design section 6): JSON with the event model's parameters.

Required keys: ``c`` (list, sum 1), ``K`` (list, cylinder-number order),
``time_constant_s``, ``delay_s`` (the sensor's transport delay [s], physical: the same at
every speed), ``discretisation``. Written by ``afrjax identify`` with ``format_version``
(:data:`FORMAT_VERSION`), ``operating_point`` (the ranges of speed, valve duration and
sampling phase of the data it came from), ``delay_events`` (the delay in events at the
operating point's mean speed, sampled at the exhaust BDC; for other tools), ``fitness``,
``std_errors``, ``warnings``, ``air_path`` (``"emvt"``: K relative to the air-flow
cubic's charge, the default for files that do not say; ``"charge"``: K relative to the log's
ECU air charge ``air_mg``), ``mixing`` (``"mass"`` or ``"afr"``, :mod:`afrjax.plant.mixing`;
``"afr"`` for files that do not say), ``deviation`` (``"air"``, the default, or ``"fuel"``: the
side K is on when mixing by mass) and more; read by ``afrjax estimate``, which ignores keys it
does not know. ``c_phase`` (optional, one row of taps per exhaust phase) is used by the
periodic observer.

Files from before version 2 have ``delay_events`` and no ``delay_s``: their delay stays
that many events at whatever speed a log runs (as they were used then).
"""
from __future__ import annotations

import math
import os
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from .errors import AfrjaxError
from .io import read_json, write_json

#: the version written; files without ``format_version`` are version 1 (delay in events)
FORMAT_VERSION = 2
#: the newest version read: 3 is a map (:mod:`afrjax.paramsmap`), whose top level is one point
MAX_READ_VERSION = 3
REQUIRED_KEYS = ("c", "K", "time_constant_s", "delay_s", "discretisation")
#: what a version-1 file has instead of ``delay_s``
LEGACY_DELAY_KEY = "delay_events"
#: the ``air_path`` values a file may hold (:attr:`IdentifiedParams.air_path`)
AIR_PATHS = ("emvt", "charge")


@dataclass(frozen=True)
class IdentifiedParams:
    """The parameters an observer needs, plus whatever else the file carried (``extra``)."""

    c: np.ndarray
    K: np.ndarray
    time_constant_s: float
    delay_events: float
    discretisation: str
    c_phase: np.ndarray | None = None
    extra: dict[str, Any] = field(default_factory=dict)
    #: the physical delay [s]; ``None`` for a version-1 file (``delay_events`` at any speed)
    delay_s: float | None = None

    def delay_events_at(self, period_s, sample_phase_deg=0.0):
        """The delay the event model sees at event period(s) ``period_s`` [s] and sampling
        phase(s) ``sample_phase_deg`` [deg CA] (broadcasting; numpy)."""
        from .plant.sensor import event_angle_deg

        n_cyl = len(self.K)
        phase = np.asarray(sample_phase_deg, dtype=float) / event_angle_deg(n_cyl)
        if self.delay_s is None:
            return np.asarray(self.delay_events, dtype=float) - phase + 0.0 * np.asarray(period_s, dtype=float)
        return float(self.delay_s) / np.asarray(period_s, dtype=float) - phase

    @property
    def air_path(self) -> str:
        """The air path the parameters came from (``air_path`` in the file): ``"emvt"`` (K
        relative to the air-flow cubic's charge; files that do not say) or ``"charge"`` (K
        relative to the ECU's logged air charge)."""
        return str(self.extra.get("air_path", "emvt"))

    @property
    def mixing(self) -> str:
        """What the junction mixes in the model the parameters belong to (``mixing`` in the
        file, :mod:`afrjax.plant.mixing`): ``"mass"`` or ``"afr"`` (files that do not say:
        they were identified with the A/F mixing of afrjax before 2026-12-17)."""
        return str(self.extra.get("mixing", "afr"))

    @property
    def deviation(self) -> str:
        """Mixing by mass: the side ``K`` is on (``deviation`` in the file), ``"air"`` (files
        that do not say) or ``"fuel"`` (:data:`afrjax.plant.mixing.DEVIATIONS`)."""
        return str(self.extra.get("deviation", "air"))

    @property
    def operating_point(self) -> dict:
        """``{"speed_rpm": [lo, hi], "ivo_duration_deg": [lo, hi], ...}`` of the data the
        parameters came from (empty for files that do not say)."""
        op = self.extra.get("operating_point")
        return dict(op) if isinstance(op, dict) else {}

    def event_model_params(self, airflow_coeffs=None, airflow_speed_rpm=None, *, period_s=None,
                           sample_phase_deg=0.0):
        """As :class:`~afrjax.plant.event_model.EventModelParams`; the air-flow cubic from the
        args, else the file's ``airflow`` entry (written by ``afrjax identify``), else eq. 8.
        The delay: at ``period_s`` and ``sample_phase_deg`` (:meth:`delay_events_at`; may be
        per event), or (``period_s=None``) ``delay_events``, the file's operating point."""
        from .paper import PAPER_AIRFLOW_COEFFS, PAPER_AIRFLOW_SPEED_RPM
        from .plant.event_model import make_params

        carried = self.extra.get("airflow") or {}
        airflow_coeffs = carried.get("airflow_coeffs") if airflow_coeffs is None else airflow_coeffs
        airflow_speed_rpm = carried.get("airflow_speed_rpm") if airflow_speed_rpm is None else airflow_speed_rpm

        delay = self.delay_events if period_s is None else self.delay_events_at(period_s, sample_phase_deg)
        return make_params(self.K, self.c, self.time_constant_s, delay,
                           PAPER_AIRFLOW_COEFFS if airflow_coeffs is None else airflow_coeffs,
                           PAPER_AIRFLOW_SPEED_RPM if airflow_speed_rpm is None else airflow_speed_rpm)


def _num_list(obj, key: str, where: str) -> np.ndarray:
    v = obj[key]
    if not isinstance(v, list) or not v or not all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in v):
        raise AfrjaxError(f"{where}: {key!r} must be a non-empty list of numbers")
    arr = np.asarray(v, dtype=float)
    if not np.all(np.isfinite(arr)):
        raise AfrjaxError(f"{where}: {key!r} has a non-finite entry")
    return arr


def _number(obj, key: str, where: str) -> float:
    v = obj[key]
    if not isinstance(v, (int, float)) or isinstance(v, bool) or not math.isfinite(v):
        raise AfrjaxError(f"{where}: {key!r} must be a finite number, got {v!r}")
    return float(v)


#: the config key whose range (:mod:`afrjax.config`'s table) each parameter must satisfy
CONFIG_KEYS = {"c": "mixing.c", "K": "engine.K", "time_constant_s": "sensor.time_constant_s",
               "delay_s": "sensor.delay_s", "delay_events": "sensor.delay_events",
               "discretisation": "sensor.discretisation"}


def params_from_dict(obj: dict, *, n_cyl: int | None = None, where: str = "params",
                     max_delay_events: int | None = None) -> IdentifiedParams:
    """Validate a parameter mapping with the config schema's own ranges; one-line
    :class:`AfrjaxError` naming the key. The one bound that names another setting, the delay
    line's length (``sensor.max_delay_events``), is ``max_delay_events`` (default: the
    schema's)."""
    from .config import check_value

    limits = None if max_delay_events is None else {"sensor": {"max_delay_events": int(max_delay_events)}}

    legacy = "delay_s" not in obj and LEGACY_DELAY_KEY in obj
    missing = [k for k in REQUIRED_KEYS if k not in obj and not (legacy and k == "delay_s")]
    if missing:
        raise AfrjaxError(f"{where}: missing key {missing[0]!r} (required: {', '.join(REQUIRED_KEYS)}; "
                          f"files before version {FORMAT_VERSION} have {LEGACY_DELAY_KEY!r} instead of 'delay_s')")
    version = obj.get("format_version", 1 if legacy else FORMAT_VERSION)
    if not isinstance(version, int) or isinstance(version, bool) or not 1 <= version <= MAX_READ_VERSION:
        raise AfrjaxError(f"{where}: 'format_version' {version!r} is not one this afrjax reads "
                          f"(1..{MAX_READ_VERSION}); a newer afrjax wrote it?")
    c = _num_list(obj, "c", where)
    K = _num_list(obj, "K", where)
    T = _number(obj, "time_constant_s", where)
    delay_s = None if legacy else _number(obj, "delay_s", where)
    d = _number(obj, LEGACY_DELAY_KEY, where) if LEGACY_DELAY_KEY in obj else math.nan
    disc = obj["discretisation"]
    checks = [("c", c.tolist()), ("K", K.tolist()), ("time_constant_s", T), ("discretisation", disc)]
    # the delay in events of a version-1 file is what the log's delay line must hold
    checks.append(("delay_events", d) if legacy else ("delay_s", delay_s))
    for key, value in checks:
        # a list's length is the log's (n_cyl below), not the config's
        msg = check_value(CONFIG_KEYS[key], value, limits, check_length=False)
        if msg:
            raise AfrjaxError(f"{where}: {key!r} {msg}")
    if abs(c.sum() - 1.0) > 1e-3:
        raise AfrjaxError(f"{where}: 'c' must sum to 1 (mass conservation), got sum {c.sum():.6g}")
    if n_cyl is not None and len(K) != n_cyl:
        raise AfrjaxError(f"{where}: 'K' has {len(K)} entries, the engine has {n_cyl} cylinders")
    c_phase = None
    if obj.get("c_phase") is not None:
        cp = obj["c_phase"]
        try:
            c_phase = np.asarray(cp, dtype=float)
        except (TypeError, ValueError):
            raise AfrjaxError(f"{where}: 'c_phase' must be a list of lists of numbers") from None
        if c_phase.ndim != 2 or c_phase.shape[0] != len(K) or not np.all(np.isfinite(c_phase)):
            raise AfrjaxError(f"{where}: 'c_phase' must have one row of finite taps per cylinder ({len(K)})")
    af = obj.get("airflow")
    if af is not None:
        if not isinstance(af, dict) or "airflow_coeffs" not in af or "airflow_speed_rpm" not in af:
            raise AfrjaxError(f"{where}: 'airflow' must hold 'airflow_coeffs' and 'airflow_speed_rpm'")
        if len(_num_list(af, "airflow_coeffs", where)) != 4 or not _number(af, "airflow_speed_rpm", where) > 0:
            raise AfrjaxError(f"{where}: 'airflow' needs 4 cubic coefficients and a positive speed")
    if obj.get("air_path", "emvt") not in AIR_PATHS:
        raise AfrjaxError(f"{where}: 'air_path' must be one of {', '.join(AIR_PATHS)}, got {obj.get('air_path')!r}")
    from .plant.mixing import DEVIATIONS, MIXINGS

    if obj.get("mixing", "afr") not in MIXINGS:
        raise AfrjaxError(f"{where}: 'mixing' must be one of {', '.join(MIXINGS)}, got {obj.get('mixing')!r}")
    if obj.get("deviation", "air") not in DEVIATIONS:
        raise AfrjaxError(f"{where}: 'deviation' must be one of {', '.join(DEVIATIONS)}, got {obj.get('deviation')!r}")
    op = obj.get("operating_point")
    if op is not None and not (isinstance(op, dict) and all(
            isinstance(v, list) and len(v) == 2 and all(isinstance(x, (int, float)) and not isinstance(x, bool)
                                                         for x in v) for v in op.values())):
        raise AfrjaxError(f"{where}: 'operating_point' must map names to [low, high] ranges")
    extra = {k: v for k, v in obj.items()
             if k not in REQUIRED_KEYS + (LEGACY_DELAY_KEY, "c_phase", "format_version", "map")}
    return IdentifiedParams(c, K, T, d, disc, c_phase, extra, delay_s)


def read_params(path: str | os.PathLike, *, n_cyl: int | None = None,
                max_delay_events: int | None = None) -> IdentifiedParams:
    """Read and validate a PARAMS.json file (ranges as :func:`params_from_dict`)."""
    return params_from_dict(read_json(path), n_cyl=n_cyl, where=str(path), max_delay_events=max_delay_events)


def params_to_dict(p: IdentifiedParams) -> dict:
    out: dict[str, Any] = {"format_version": FORMAT_VERSION if p.delay_s is not None else 1}
    out.update({"c": [float(x) for x in p.c], "K": [float(x) for x in p.K],
                "time_constant_s": float(p.time_constant_s)})
    if p.delay_s is not None:
        out["delay_s"] = float(p.delay_s)
    if math.isfinite(float(p.delay_events)):
        out[LEGACY_DELAY_KEY] = float(p.delay_events)
    out["discretisation"] = p.discretisation
    if p.c_phase is not None:
        out["c_phase"] = np.asarray(p.c_phase, dtype=float).tolist()
    out.update(p.extra)
    return out


def write_params(path: str | os.PathLike, p: IdentifiedParams, *, force: bool = False):
    """Write PARAMS.json (refuses to overwrite unless ``force``)."""
    return write_json(path, params_to_dict(p), force)
