"""``afrjax estimate LOG.csv --params PARAMS.json --out EST.csv [key=value ...]``.

Runs the Kalman observer of ``cfg.observer`` over an event log with identified
parameters and writes, per event, ``event``, ``cylinder``, ``afr_est_1..N`` (each
cylinder's current estimate, by cylinder number), ``afr_cylinder_est`` (the exhausting
cylinder's estimate) and, when the log has it, ``afr_cylinder``. With ``afr_cylinder`` it
prints the steady-state and overall maximum relative errors
(:func:`afrjax.observer.estimation_errors`), and those of the trivial estimator (every
cylinder = the sensor's window mean, :func:`afrjax.observer.trivial_estimation_errors`).

Several logs (or a folder of logs): ``afrjax estimate LOG1.csv LOG2.csv ... --params
PARAMS.json --out DIR`` writes ``DIR/<log name>.csv`` per log in one process; a log that
fails is named in one line and skipped, the others are written, and the exit status is 2.
"""
from __future__ import annotations

from ._common import add_force, add_logs, add_overrides, check_out, check_out_folder, log_paths, setup


def add_parser(sub) -> None:
    p = sub.add_parser("estimate", help="estimate every cylinder's A/F from an event log",
                       description="Run the Kalman observer over LOG.csv with the identified "
                                   "parameters of PARAMS.json and write EST.csv.")
    add_logs(p)
    p.add_argument("--params", required=True, metavar="PARAMS.json",
                   help="identified parameters (c, K, time_constant_s, delay_s, discretisation), or a "
                        "map of them over speed x load (the scheduled observer)")
    p.add_argument("--out", required=True, metavar="EST.csv",
                   help="estimates to write (CSV; several logs: the folder of their estimates)")
    add_force(p)
    add_overrides(p)
    p.set_defaults(run=run)


def estimates_csv(log, est, meta: dict[str, str]) -> str:
    """The text of EST.csv: ``# key: value`` lines, header, one row per event."""
    from ..data.csvtable import csv_text, format_column

    n_cyl = log.n_cyl
    header = ["event", "cylinder", *(f"afr_est_{i}" for i in range(1, n_cyl + 1)), "afr_cylinder_est"]
    cols = [est.afr_est[:, i] for i in range(n_cyl)] + [est.afr_cylinder_est]
    if log.afr_cylinder is not None:
        header.append("afr_cylinder")
        cols.append(log.afr_cylinder)
    columns = [format_column(log.event, integer=True), format_column(log.cylinder, integer=True),
               *(format_column(c) for c in cols)]
    return csv_text(header, zip(*columns), meta)


def settling_text(cycles, most: int = 8) -> str:
    """Settling times for the summary line; a long list as its range, median and count."""
    import numpy as np

    c = np.asarray(cycles, dtype=float)
    if len(c) <= most:
        return ", ".join("never" if not np.isfinite(s) else f"{s:g}" for s in c)
    ok = c[np.isfinite(c)]
    spread = f"{ok.min():g} .. {ok.max():g}, median {np.median(ok):g}" if ok.size else "none settle"
    return f"{spread}; {len(c) - ok.size} of {len(c)} never"


def _pct(x: float) -> str:
    import numpy as np

    return "n/a" if not np.isfinite(x) else f"{100 * x:.3f} %"


def run(args) -> int:
    logs = log_paths(args)
    if logs is not None:
        return _run_many(args, logs)
    from ..paramsmap import read_params_or_map
    from ..workflows.logs import load_log_from_config as load_log

    check_out(args)  # fail before the work
    cfg = setup(args.overrides)
    log = load_log(args.log, cfg)
    params = read_params_or_map(args.params, n_cyl=log.n_cyl,
                                max_delay_events=cfg.sensor.max_delay_events)
    _estimate(args, log, args.log, params, args.out, cfg)
    return 0


def _run_many(args, paths) -> int:
    """Several logs, one process: each log's EST.csv in the folder ``--out``; logs of one
    length share one compiled filter."""
    from ..errors import AfrjaxError
    from ..paramsmap import read_params_or_map
    from ..workflows.logs import load_log_from_config as load_log
    from ._common import skip_failed

    outs = check_out_folder(args, paths, ".csv")  # fail before the work
    cfg = setup(args.overrides)
    params = read_params_or_map(args.params, n_cyl=cfg.engine.n_cyl,
                                max_delay_events=cfg.sensor.max_delay_events)
    n_failed = 0
    for path, out in zip(paths, outs):
        try:
            log = load_log(path, cfg)
            _estimate(args, log, path, params, out, cfg)
        except (AfrjaxError, OSError) as exc:
            skip_failed(path, exc)
            n_failed += 1
    print(f"{len(paths) - n_failed} of {len(paths)} logs estimated")
    return 2 if n_failed else 0


def _estimate(args, log, log_path, params, out, cfg) -> None:
    """Estimate one log, write ``out`` and print its summary."""
    from pathlib import Path

    import numpy as np

    from ..io import atomic_write_text
    from ..observer import estimate_log, estimation_errors, trivial_estimation_errors
    from ..workflows.models import observer_settings_from_config

    from ..observer.observability import log_pattern_margin
    from ..observer.scheduled import log_pattern_margin_map
    from ..paramsmap import ParamsMap

    o = cfg.observer
    est = estimate_log(log, params, observer_settings_from_config(cfg))
    is_map = isinstance(params, ParamsMap)
    margin = log_pattern_margin_map(log, params) if is_map else log_pattern_margin(log, params)
    disc = params.central().discretisation if is_map else params.discretisation
    meta = {"afrjax": "cylinder A/F estimates", "log": str(log_path), "params": str(args.params),
            "model": est.observer, "model_setting": str(o.model), "discretisation": disc, "q": repr(float(o.q)),
            "q_step": repr(float(o.q_step)), "r": repr(float(o.r)),
            "gate_chi2": repr(float(o.gate_chi2)), "steady_state": str(bool(o.steady_state)),
            "observability_rank": f"{est.observability.rank} of {est.observability.n_state}",
            "pattern_margin": f"{margin:.4g}",
            "firing_order": "-".join(map(str, log.firing_order))}
    if is_map:  # the scheduled observer: say over what
        meta["params_map"] = (f"{params.shape[0]} x {params.shape[1]} points, speed_rpm "
                              f"{params.ranges['speed_rpm'][0]:g}..{params.ranges['speed_rpm'][1]:g}, "
                              f"{params.load_key} {params.ranges[params.load_key][0]:g}.."
                              f"{params.ranges[params.load_key][1]:g}")
    text = estimates_csv(log, est, meta)
    Path(out).parent.mkdir(exist_ok=True)  # a several-log call's folder, made on its first file
    atomic_write_text(out, text, args.force)
    n_missing = int(np.sum(~np.isfinite(log.afr_sensor)))
    print(f"wrote {out}: {log.n_events} events, observer {est.observer} ({disc}){', scheduled by the map' if is_map else ''}, "
          f"{n_missing} missing and {int(est.result.n_rejected)} gated samples; pattern margin {margin:.3g} "
          f"(the cylinder pattern's smallest gain to the sensor against DC, as sampled)")
    if log.afr_cylinder is not None:
        e = estimation_errors(est.afr_est, est.afr_cylinder_est, log, settle_tol=o.settle_tol)
        settle = settling_text(e.settling_cycles)
        print(f"max relative error: steady state {_pct(e.steady_max)} (exhausting cylinder "
              f"{_pct(e.steady_max_exhausting)}; against the steady windows' mean true A/F "
              f"{_pct(e.steady_max_vs_mean)}), overall {_pct(e.overall_max)}; "
              f"{len(e.segments)} segments, settling to {100 * o.settle_tol:g} % after "
              f"[{settle}] cycles")
        t = trivial_estimation_errors(log, settle_tol=o.settle_tol)
        print(f"trivial estimator (every cylinder = the sensor's window mean): steady state "
              f"{_pct(t.steady_max)}, against the windows' mean true A/F {_pct(t.steady_max_vs_mean)}")
