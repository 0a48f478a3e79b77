"""Conventional engines (air charge given): the CLI round trip on logs without valve durations.

    python experiments/air_charge.py [key=value ...]

On the reference engine (``plant=engine``, noise 0.02 A/F, 0.5 % charge scatter) with
``engine.air_path=charge`` (the logs carry ``air_mg``, the ECU's cylinder-common charge, and
no ``ivo_duration_deg``), at 1600 and 3000 rpm and seeds 0 and 1: ``afrjax simulate``
``scenario=identification``, ``afrjax identify``, ``afrjax simulate scenario=ivct-steps``
(the valve steps become per-cylinder fuel steps with the same A/F pattern), then the
estimate ``afrjax estimate`` makes, scored against the steady windows' mean true A/F. The
same with the EMVT air path (the paper's logs) beside it, and the trivial estimator.
"""
import tempfile
from pathlib import Path

import numpy as np

from afrjax.cli import main
from afrjax.config import load_config
from afrjax.data.eventlog import read_event_log
from afrjax.observer import estimate_log, estimation_errors
from afrjax.observer.estimate import trivial_estimation_errors
from afrjax.paramsfile import read_params
from afrjax.report.experiment import run_experiment
from afrjax.workflows.models import observer_settings_from_config
from afrjax.workflows.scenarios import charge_path_K

SPEEDS_RPM = (1600.0, 3000.0)
SEEDS = (0, 1)


def _cli(*args):
    rc = main([str(a) for a in args])
    if rc != 0:
        raise RuntimeError(f"afrjax {' '.join(map(str, args))} exited {rc}")


def case(tmp: Path, base, air_path: str, speed: float, seed: int) -> dict:
    over = [*base, "plant=engine", f"engine.air_path={air_path}", f"engine.speed_rpm={speed:g}", f"seed={seed}"]
    name = f"{air_path}_{speed:g}_{seed}"
    ident, params, steps = tmp / f"{name}_ident.csv", tmp / f"{name}.json", tmp / f"{name}_steps.csv"
    _cli("simulate", "--out", ident, "scenario=identification", *over)
    _cli("identify", ident, "--out", params, "--no-progress", *over)
    _cli("simulate", "--out", steps, "scenario=ivct-steps", *over)
    cfg = load_config(over)
    log = read_event_log(steps)
    p = read_params(params)
    est = estimate_log(log, p, observer_settings_from_config(cfg), warn=False)
    e = estimation_errors(est.afr_est, est.afr_cylinder_est, log)
    t = trivial_estimation_errors(log)
    row = {"air_path": air_path, "speed_rpm": speed, "seed": seed, "log_has_ivo": log.ivo_duration_deg is not None,
           "steady_pct_vs_mean": 100 * e.steady_max_vs_mean, "trivial_pct_vs_mean": 100 * t.steady_max_vs_mean,
           "K": [float(v) for v in p.K], "K_se": (p.extra.get("std_errors") or {}).get("K"),
           "K_log": [float(v) for v in charge_path_K(cfg)] if air_path == "charge" else None,
           "params_air_path": p.air_path}
    print(f"{air_path:6s} {speed:6g} rpm seed {seed}: {row['steady_pct_vs_mean']:.2f} % vs window mean "
          f"(trivial {row['trivial_pct_vs_mean']:.2f} %), K = {np.round(p.K, 4).tolist()}", flush=True)
    return row


def body(cfg, run):
    import sys

    base = [a for a in sys.argv[1:] if "=" in a]  # the user's overrides, on every command
    speeds = [float(cfg.engine.speed_rpm)] if any(a.startswith("engine.speed_rpm=") for a in base) else SPEEDS_RPM
    seeds = [int(cfg.seed)] if any(a.startswith("seed=") for a in base) else SEEDS
    paths = [cfg.engine.air_path] if any(a.startswith("engine.air_path=") for a in base) else ("charge", "emvt")
    base = [a for a in base if not a.startswith(("engine.speed_rpm=", "seed=", "engine.air_path="))]
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for speed in speeds:
            for seed in seeds:
                for air_path in paths:
                    rows.append(case(Path(tmp), base, air_path, speed, seed))
    return {"cases": rows}


if __name__ == "__main__":
    raise SystemExit(run_experiment("air_charge", body))
