"""``afrjax simulate --out LOG.csv [key=value ...]``: an event log of a scenario."""
from __future__ import annotations

from ._common import add_force, add_overrides, check_out, setup


def add_parser(sub) -> None:
    p = sub.add_parser("simulate", help="simulate a scenario into an event log (CSV)",
                       description="Simulate cfg.scenario on cfg.plant and write an event log.")
    p.add_argument("--out", required=True, help="event-log CSV to write")
    add_force(p)
    add_overrides(p)
    p.set_defaults(run=run)


def summary(log) -> str:
    import numpy as np

    from ..workflows.grid import is_grid_log, split_grid_log

    s = log.afr_sensor[~np.isnan(log.afr_sensor)]
    if is_grid_log(log):  # the sensor steps are sets of the log, not steady sets
        g = split_grid_log(log)
        n_steady = sum(len(np.unique(p.steady.set)) for p in g.points)
        n_steps = sum(p.step is not None for p in g.points)
        sets = (f"{len(g.points)} grid points ({len(g.speed_rpm)} speeds x {len(g.load)} loads), "
                f"{n_steady} steady sets and {n_steps} sensor steps")
    else:
        sets = f"{len(np.unique(log.set[log.set >= 0])) if log.set is not None else 0} steady sets"
    lines = [f"{log.n_events} events ({log.n_events // log.n_cyl} cycles), {sets}, "
             f"firing order {'-'.join(map(str, log.firing_order))}",
             f"sensor A/F {s.min():.3f} .. {s.max():.3f} (mean {s.mean():.3f})"]
    if log.afr_cylinder is not None:
        means = [log.afr_cylinder[log.cylinder == c].mean() for c in range(1, log.n_cyl + 1)]
        lines.append("mean cylinder A/F " + ", ".join(f"#{c}: {m:.3f}" for c, m in enumerate(means, 1)))
    return "\n".join(lines)


def run(args) -> int:
    from ..data.eventlog import write_event_log
    from ..workflows.scenarios import simulate_log

    check_out(args)  # fail before the work
    cfg = setup(args.overrides)
    log = simulate_log(cfg)
    write_event_log(log, args.out, force=args.force)
    print(f"wrote {args.out}: plant={cfg.plant} scenario={cfg.scenario} seed={cfg.seed}")
    print(summary(log))
    return 0
