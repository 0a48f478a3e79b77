"""``afrjax identify LOG.csv --out PARAMS.json [key=value ...]``: identify the event model.

Several logs (or a folder of logs): ``afrjax identify LOG1.csv LOG2.csv ... --out DIR``
writes ``DIR/<log name>.json`` per log, in one process and one compiled call
(:func:`afrjax.workflows.identify.identify_logs`); a log that fails is named in one line
and skipped, the others are written, and the exit status is 2.
"""
from __future__ import annotations

import time

from ._common import add_force, add_logs, add_overrides, check_out, check_out_folder, log_paths, setup


def add_parser(sub) -> None:
    p = sub.add_parser(
        "identify", help="identify the event model's parameters from an event log",
        description="Identify K and c (with the sensor known), all ten parameters "
                    "(identify.fit_sensor=true) or, from a sensor-step log, the sensor's time "
                    "constant and delay; write PARAMS.json (design section 6).")
    add_logs(p)
    p.add_argument("--out", required=True, help="PARAMS.json to write (several logs: the folder "
                                                "of their params files)")
    p.add_argument("--sensor", metavar="SENSOR.json",
                   help="take the known sensor (time_constant_s, delay_s) from a PARAMS.json "
                        "of a sensor-step identification instead of the config")
    p.add_argument("--airflow", metavar="AIRFLOW.json",
                   help="take the air-flow cubic (engine.airflow_*) from afrjax fit-airflow's output")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    add_force(p)
    add_overrides(p)
    p.set_defaults(run=run)


def _setup(args):
    """The config (with ``--airflow`` and ``--no-progress``) and the known sensor."""
    import warnings

    from ..errors import AfrjaxWarning
    from ..paramsfile import read_params

    overrides = list(args.overrides) + (["identify.progress=false"] if args.no_progress else [])
    if args.airflow:
        from ..data.bench import airflow_overrides, read_airflow_file

        overrides = airflow_overrides(read_airflow_file(args.airflow)) + overrides
    cfg = setup(overrides)
    sensor = None
    sensor_src = "config sensor.*"
    if args.sensor:
        sp = read_params(args.sensor, n_cyl=cfg.engine.n_cyl, max_delay_events=cfg.sensor.max_delay_events)
        sensor = sp
        sensor_src = str(args.sensor)
        if sp.discretisation != cfg.sensor.discretisation:
            warnings.warn(f"{args.sensor} was identified with discretisation {sp.discretisation!r}, "
                          f"this run uses {cfg.sensor.discretisation!r}", AfrjaxWarning)
    return cfg, sensor, {"sensor_source": sensor_src if not cfg.identify.fit_sensor else "identified"}


def _load(path, cfg):
    import warnings

    from ..errors import AfrjaxWarning
    from ..workflows.logs import load_log_from_config

    log = load_log_from_config(path, cfg)
    logged = log.meta.get("discretisation")
    if logged and logged != cfg.sensor.discretisation:
        warnings.warn(f"{path} was simulated with discretisation {logged!r}, this run uses "
                      f"{cfg.sensor.discretisation!r} (set sensor.discretisation={logged})",
                      AfrjaxWarning)
    return log


def _write(args, out, params, cfg, t0: float | None = None) -> dict:
    """Write one PARAMS.json and print its summary (with ``t0``, the command's start, also
    the timings); **returns** the timings kept out of the file."""
    import warnings

    from ..errors import AfrjaxWarning
    from ..identify.results import summary
    from ..paramsfile import write_params

    if params.extra.get("variant") == "sensor-step":
        params.extra.pop("sensor_source", None)
    timings = params.extra.pop("timings", {})  # kept out: the same log and seed give the same file
    params.extra["airflow"] = {"airflow_coeffs": [float(x) for x in cfg.engine.airflow_coeffs],
                               "airflow_speed_rpm": float(cfg.engine.airflow_speed_rpm),
                               "source": str(args.airflow) if args.airflow else "config engine.airflow_*"}
    write_params(out, params, force=args.force)
    print(f"wrote {out}")
    print(summary(params))
    if t0 is not None:
        timings["command_s"] = time.perf_counter() - t0
        _print_timings(timings)
    for w in params.extra.get("warnings", []):
        warnings.warn(w, AfrjaxWarning)
    return timings


def _print_timings(timings: dict) -> None:
    print("timings: " + ", ".join(f"{k} {v:.2f} s" for k, v in timings.items() if k.endswith("_s") and isinstance(v, (int, float))))


def run(args) -> int:
    t0 = time.perf_counter()
    logs = log_paths(args)
    if logs is not None:
        return _run_many(args, logs, t0)
    check_out(args)  # fail before the work
    cfg, sensor, extra = _setup(args)
    log = _load(args.log, cfg)
    from ..workflows.grid import is_grid_log

    if is_grid_log(log):
        _write_map(args, args.out, log, cfg, sensor, extra, str(args.log))
        _print_timings({"command_s": time.perf_counter() - t0})
        return 0
    from ..workflows.identify import identify_log

    params = identify_log(log, cfg, sensor=sensor, source=str(args.log), extra=extra)
    _write(args, args.out, params, cfg, t0)
    return 0


def _write_map(args, out, log, cfg, sensor, extra, source: str) -> None:
    """A log over several operating points: identify every point, write a map file ``out``."""
    import warnings

    from ..errors import AfrjaxWarning
    from ..paramsmap import write_map
    from ..workflows.grid import identify_grid, map_summary, map_warnings

    res = identify_grid(log, cfg, sensor=sensor, source=source, extra=extra)
    m = res.map
    airflow = {"airflow_coeffs": [float(x) for x in cfg.engine.airflow_coeffs],
               "airflow_speed_rpm": float(cfg.engine.airflow_speed_rpm),
               "source": str(args.airflow) if args.airflow else "config engine.airflow_*"}
    for row in m.points:
        for p in row:
            p.extra["airflow"] = airflow
    write_map(out, m, force=args.force)
    print(f"wrote {out}")
    print(map_summary(m))
    for w in map_warnings(m):
        warnings.warn(w, AfrjaxWarning)


def _run_many(args, paths, t0) -> int:
    from ..errors import AfrjaxError
    from ..workflows.grid import is_grid_log
    from ..workflows.identify import identify_logs
    from ._common import skip_failed

    outs = check_out_folder(args, paths, ".json")  # fail before the work
    cfg, sensor, extra = _setup(args)
    logs, todo = [], []
    n_failed = 0
    for path, out in zip(paths, outs):
        try:
            log = _load(path, cfg)
            if is_grid_log(log):  # a map per grid log, each in its own call (its points are the batch)
                out.parent.mkdir(exist_ok=True)
                _write_map(args, out, log, cfg, sensor, extra, str(path))
                continue
            logs.append(log)
            todo.append((path, out))
        except (AfrjaxError, OSError) as exc:
            skip_failed(path, exc)
            n_failed += 1
    timings = {}
    results = identify_logs(logs, cfg, sensor=sensor, sources=[str(p) for p, _ in todo], extra=extra) if logs else []
    for (path, out), params in zip(todo, results):
        if isinstance(params, AfrjaxError):
            skip_failed(path, params)
            n_failed += 1
            continue
        out.parent.mkdir(exist_ok=True)
        timings = _write(args, out, params, cfg)
    timings["command_s"] = time.perf_counter() - t0
    _print_timings(timings)
    print(f"{len(paths) - n_failed} of {len(paths)} logs identified")
    return 2 if n_failed else 0
