"""One entry point for every log a command accepts: event-log CSV, MDF, time-based CSV."""
from __future__ import annotations

import os
from pathlib import Path

from omegaconf import DictConfig

from ..errors import AfrjaxError
from .csvtable import csv_header
from .eventlog import EventLog, read_event_log
from .measurement import import_measurement, is_mdf


def load_log(path: str | os.PathLike, cfg: DictConfig) -> EventLog:
    """Read ``path`` as an event log, importing a time-based measurement on the fly.

    MDF4/MDF3 (by suffix or magic bytes) and CSVs without an ``event`` column go through
    :func:`~afrjax.data.measurement.import_measurement` with the ``channels`` config; an
    event-log CSV is read and validated against the engine of ``cfg``.
    """
    p = Path(path)
    if not p.is_file():
        raise AfrjaxError(f"{p}: no such file")
    try:
        header = [] if is_mdf(p) or p.suffix.lower() == ".json" else csv_header(p)
    except AfrjaxError:
        raise AfrjaxError(f"{p}: not a text (CSV) file and not MDF") from None
    if is_mdf(p) or (p.suffix.lower() != ".json" and "event" not in header and cfg.channels.time in header):
        return import_measurement(p, cfg)
    log = read_event_log(p, firing_order=None, ivo_range_deg=tuple(cfg.engine.airflow_range_deg),
                         afr_range=(cfg.sensor.afr_min, cfg.sensor.afr_max))
    if log.n_cyl != cfg.engine.n_cyl:
        raise AfrjaxError(f"{p}: the log has {log.n_cyl} cylinders, the config has engine.n_cyl={cfg.engine.n_cyl}")
    if tuple(log.firing_order) != tuple(cfg.engine.firing_order):
        raise AfrjaxError(f"{p}: the log's firing order {'-'.join(map(str, log.firing_order))} differs from "
                          f"engine.firing_order={list(cfg.engine.firing_order)}; override engine.firing_order")
    return log
