"""One entry point for every log a command accepts: event-log CSV, MDF, time-based CSV."""
from __future__ import annotations

import os
from pathlib import Path

from ..errors import AfrjaxError
from .csvtable import csv_header
from .eventlog import EventLog, LogSpec, read_event_log, select_air_path
from .measurement import import_measurement, is_mdf


def load_log(path: str | os.PathLike, channels, spec: LogSpec) -> EventLog:
    """Read ``path`` as an event log, importing a time-based measurement on the fly.

    MDF4/MDF3 (by suffix or magic bytes) and CSVs without an ``event`` column go through
    :func:`~afrjax.data.measurement.import_measurement` with the channel map ``channels``; an
    event-log CSV is read and validated against ``spec`` (cylinders and firing order
    included), on the air path ``spec.air_path`` (:func:`~afrjax.data.eventlog.select_air_path`). From a config: :func:`afrjax.workflows.logs.load_log_from_config`.
    """
    p = Path(path)
    if not p.is_file():
        raise AfrjaxError(f"{p}: no such file")
    try:
        header = [] if is_mdf(p) or p.suffix.lower() == ".json" else csv_header(p)
    except AfrjaxError:
        raise AfrjaxError(f"{p}: not a text (CSV) file and not MDF") from None
    if is_mdf(p) or (p.suffix.lower() != ".json" and "event" not in header and channels.time in header):
        return select_air_path(import_measurement(p, channels, spec), spec.air_path)
    log = read_event_log(p, firing_order=None, ivo_range_deg=tuple(spec.ivo_range_deg),
                         afr_range=tuple(spec.afr_range))
    if log.n_cyl != spec.n_cyl:
        raise AfrjaxError(f"{p}: the log has {log.n_cyl} cylinders, the config has engine.n_cyl={spec.n_cyl}")
    if tuple(log.firing_order) != tuple(spec.firing_order):
        raise AfrjaxError(f"{p}: the log's firing order {'-'.join(map(str, log.firing_order))} differs from "
                          f"engine.firing_order={list(spec.firing_order)}; override engine.firing_order")
    return select_air_path(log, spec.air_path)
