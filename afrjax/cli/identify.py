"""``afrjax identify LOG.csv --out PARAMS.json [key=value ...]``: identify the event model."""
from __future__ import annotations

import time

from ._common import add_force, add_overrides, check_out, setup


def add_parser(sub) -> None:
    p = sub.add_parser(
        "identify", help="identify the event model's parameters from an event log",
        description="Identify K and c (with the sensor known), all ten parameters "
                    "(identify.fit_sensor=true) or, from a sensor-step log, the sensor's time "
                    "constant and delay; write PARAMS.json (design section 6).")
    p.add_argument("log", metavar="LOG.csv", help="event log (CSV), or an MDF4/MDF3 or time-based CSV "
                                                "measurement (imported with the channels.* map)")
    p.add_argument("--out", required=True, help="PARAMS.json to write")
    p.add_argument("--sensor", metavar="SENSOR.json",
                   help="take the known sensor (time_constant_s, delay_events) from a PARAMS.json "
                        "of a sensor-step identification instead of the config")
    p.add_argument("--airflow", metavar="AIRFLOW.json",
                   help="take the air-flow cubic (engine.airflow_*) from afrjax fit-airflow's output")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    add_force(p)
    add_overrides(p)
    p.set_defaults(run=run)


def run(args) -> int:
    import warnings

    from ..workflows.logs import load_log_from_config as load_log
    from ..errors import AfrjaxWarning
    from ..paramsfile import read_params, write_params

    t0 = time.perf_counter()
    check_out(args)  # fail before the work
    overrides = list(args.overrides) + (["identify.progress=false"] if args.no_progress else [])
    if args.airflow:
        from ..data.bench import airflow_overrides, read_airflow_file

        overrides = airflow_overrides(read_airflow_file(args.airflow)) + overrides
    cfg = setup(overrides)
    log = load_log(args.log, cfg)
    sensor = None
    sensor_src = "config sensor.*"
    if args.sensor:
        sp = read_params(args.sensor, n_cyl=cfg.engine.n_cyl, cfg=cfg)
        sensor = sp
        sensor_src = str(args.sensor)
        if sp.discretisation != cfg.sensor.discretisation:
            warnings.warn(f"{args.sensor} was identified with discretisation {sp.discretisation!r}, "
                          f"this run uses {cfg.sensor.discretisation!r}", AfrjaxWarning)
    logged = log.meta.get("discretisation")
    if logged and logged != cfg.sensor.discretisation:
        warnings.warn(f"{args.log} was simulated with discretisation {logged!r}, this run uses "
                      f"{cfg.sensor.discretisation!r} (set sensor.discretisation={logged})",
                      AfrjaxWarning)
    from ..workflows.identify import identify_log

    extra = {"sensor_source": sensor_src if not cfg.identify.fit_sensor else "identified"}
    params = identify_log(log, cfg, sensor=sensor, source=str(args.log), extra=extra)
    if params.extra.get("variant") == "sensor-step":
        params.extra.pop("sensor_source", None)
    timings = params.extra.pop("timings", {})  # kept out: the same log and seed give the same file
    params.extra["airflow"] = {"airflow_coeffs": [float(x) for x in cfg.engine.airflow_coeffs],
                               "airflow_speed_rpm": float(cfg.engine.airflow_speed_rpm),
                               "source": str(args.airflow) if args.airflow else "config engine.airflow_*"}
    write_params(args.out, params, force=args.force)
    from ..identify.results import summary

    timings["command_s"] = time.perf_counter() - t0
    print(f"wrote {args.out}")
    print(summary(params))
    print("timings: " + ", ".join(f"{k} {v:.2f} s" for k, v in timings.items() if k.endswith("_s") and isinstance(v, (int, float))))
    for w in params.extra.get("warnings", []):
        warnings.warn(w, AfrjaxWarning)
    return 0
