"""``afrjax import MEASUREMENT --out LOG.csv [key=value ...]``: time-based log -> event log."""
from __future__ import annotations

from ._common import add_force, add_overrides, check_out


def add_parser(sub) -> None:
    p = sub.add_parser("import", help="resample an MDF4/MDF3 or time-based CSV measurement to an event log",
                       description="Resample a time-based measurement to exhaust events (channel map: "
                                   "the channels.* config keys).")
    p.add_argument("measurement", help="MDF4/MDF3 file or time-based CSV")
    p.add_argument("--out", required=True, help="event-log CSV to write")
    add_force(p)
    add_overrides(p)
    p.set_defaults(run=run)


def summary(log) -> str:
    import numpy as np

    s = log.afr_sensor
    missing = int(np.isnan(s).sum())
    return "\n".join([
        f"{log.n_events} events ({log.n_events / log.n_cyl:.1f} cycles), cylinders "
        f"{'-'.join(map(str, log.firing_order))}, first event cylinder {int(log.cylinder[0])}",
        f"speed {log.speed_rpm.min():.0f} .. {log.speed_rpm.max():.0f} rpm, "
        f"t = {log.time_s[0]:.4g} .. {log.time_s[-1]:.4g} s ({log.meta.get('event_instants', '')})",
        f"missing sensor samples: {missing} ({100.0 * missing / max(log.n_events, 1):.1f} %)",
    ])


def run(args) -> int:
    from ..config import load_config
    from ..data.eventlog import write_event_log
    from ..workflows.logs import import_measurement_from_config as import_measurement

    check_out(args)
    cfg = load_config(args.overrides)
    log = import_measurement(args.measurement, cfg)
    write_event_log(log, args.out, force=args.force)
    print(f"wrote {args.out} from {args.measurement}")
    print(summary(log))
    return 0
