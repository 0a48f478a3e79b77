"""Logs as the commands read them: the config's engine, sensor and channel map applied.

:func:`load_log_from_config` is what ``afrjax identify`` and ``afrjax estimate`` call on
their ``LOG`` argument (:func:`afrjax.data.load.load_log`: an event-log CSV, or an MDF or
time-based CSV measurement resampled to events); :func:`import_measurement_from_config` is
``afrjax import``.
"""
from __future__ import annotations

import os

from ..data.eventlog import EventLog, LogSpec
from ..data.load import load_log
from ..data.measurement import Measurement, import_measurement, resample_to_events


def log_spec(cfg) -> LogSpec:
    """:class:`~afrjax.data.eventlog.LogSpec` of ``cfg.engine`` and ``cfg.sensor``."""
    e = cfg.engine
    return LogSpec(tuple(int(c) for c in e.firing_order), float(e.stoich_afr),
                   tuple(float(x) for x in e.airflow_range_deg),
                   (float(cfg.sensor.afr_min), float(cfg.sensor.afr_max)), str(e.air_path))


def load_log_from_config(path: str | os.PathLike, cfg) -> EventLog:
    """:func:`afrjax.data.load.load_log` with ``cfg.channels`` and :func:`log_spec`."""
    return load_log(path, cfg.channels, log_spec(cfg))


def import_measurement_from_config(path: str | os.PathLike, cfg) -> EventLog:
    """:func:`afrjax.data.measurement.import_measurement` with ``cfg.channels`` and :func:`log_spec`."""
    return import_measurement(path, cfg.channels, log_spec(cfg))


def resample_from_config(meas: Measurement, cfg) -> EventLog:
    """:func:`afrjax.data.measurement.resample_to_events` with ``cfg.channels`` and :func:`log_spec`."""
    return resample_to_events(meas, cfg.channels, log_spec(cfg))
