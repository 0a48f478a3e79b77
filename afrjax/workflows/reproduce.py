"""The paper reproduced end to end on the reference engine (what ``afrjax demo`` runs).

1. Simulate, on ``plant=engine``: a sensor-step test, the 40 identification sets and the
   ``ivct-steps`` scenario (the paper's Fig. 5).
2. Identify the sensor's lag and delay from the step (assuming the mixing taps
   ``mixing.c``), then K and c with DE and polish from the identification sets with that
   sensor. (Steady sets only see the transfer function at the cycle harmonics, so a
   sensor slightly off is absorbed by c at equal fitness; refitting the sensor with the
   identified c does not sharpen either.)
3. Run the paper's observer and the augmented one on ``ivct-steps`` with the identified
   parameters; score them against the engine's true cylinder A/F.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
from omegaconf import DictConfig

from ..config import load_config, sensor_delay_s, to_container
from ..data.eventlog import EventLog
from .scenarios import simulate_log
from ..observer import estimate_log, estimation_errors, trivial_estimation_errors
from ..paramsfile import IdentifiedParams
from .identify import identify_log
from .models import engine_sensor_delay_at_speed_s

PAPER_TABLE2_DE = (0.516, 0.278, 0.132, 0.074)
PAPER_TABLE2_RLS_C1 = (0.535, 0.543, 0.563, 0.537)


@dataclass
class Reproduction:
    logs: dict[str, EventLog]
    sensor: IdentifiedParams
    model: IdentifiedParams
    effective_c: np.ndarray
    estimates: dict = field(default_factory=dict)
    errors: dict = field(default_factory=dict)
    timings: dict = field(default_factory=dict)


def with_scenario(cfg: DictConfig, scenario: str, *extra: str) -> DictConfig:
    return load_config(list(extra), base={**to_container(cfg), "scenario": scenario})


def reproduce(cfg: DictConfig, *, progress=None) -> Reproduction:
    """Run the whole pipeline on ``cfg`` (``cfg.plant`` is used as given).

    ``progress``: optional callable ``(step_name)`` called before each step.
    """
    say = progress or (lambda name: None)
    t = {}

    def timed(name, fn):
        say(name)
        t0 = time.perf_counter()
        out = fn()
        t[name] = time.perf_counter() - t0
        return out

    logs = {}
    for sc in ("sensor-step", "identification", "ivct-steps"):
        logs[sc] = timed(f"simulate {sc}", lambda: simulate_log(with_scenario(cfg, sc)))
    sensor = timed("identify sensor (step)", lambda: identify_log(logs["sensor-step"], cfg, variant="sensor-step"))
    model = timed("identify K and c (DE + polish)", lambda: identify_log(
        logs["identification"], cfg, variant="model", sensor=sensor))
    if cfg.plant == "engine":
        from ..workflows.models import effective_taps_from_config, observer_settings_from_config

        eff = timed("effective taps of the engine", lambda: np.asarray(effective_taps_from_config(cfg, n_taps=len(model.c)).c))
    else:
        eff = np.asarray(cfg.mixing.c, dtype=float)
    rep = Reproduction(logs, sensor, model, eff, timings=t)
    ivct = logs["ivct-steps"]
    for kind in ("paper", "augmented"):
        ocfg_cfg = load_config([f"observer.model={kind}"], base=to_container(cfg))
        ocfg = ocfg_cfg.observer
        est = timed(f"estimate ({kind} observer)", lambda: estimate_log(ivct, model, observer_settings_from_config(ocfg_cfg), warn=False))
        rep.estimates[kind] = est
        rep.errors[kind] = estimation_errors(est.afr_est, est.afr_cylinder_est, ivct,
                                             settle_tol=ocfg.settle_tol)
    rep.errors["trivial"] = trivial_estimation_errors(ivct, settle_tol=cfg.observer.settle_tol)
    return rep


def metrics(rep: Reproduction, cfg: DictConfig) -> dict:
    """The numbers of a reproduction as a JSON-able dict."""
    from .scenarios import true_params

    truth_K = np.asarray(true_params(cfg).K)
    true_delay_s = float(engine_sensor_delay_at_speed_s(cfg) if cfg.plant == "engine" else sensor_delay_s(cfg))
    out = {
        "plant": cfg.plant,
        "identified": {
            "c": rep.model.c.tolist(), "K": rep.model.K.tolist(),
            "time_constant_s": rep.sensor.time_constant_s, "delay_events": rep.sensor.delay_events,
            "delay_s": rep.sensor.delay_s,
            "fitness": rep.model.extra.get("fitness"), "fitness_de": rep.model.extra.get("fitness_de"),
            "sensor_fitness": rep.sensor.extra.get("fitness"),
            "std_errors": rep.model.extra.get("std_errors"), "seed_spread": rep.model.extra.get("seed_spread"),
            "c_phase": None if rep.model.c_phase is None else np.asarray(rep.model.c_phase).tolist(),
            "warnings": list(rep.model.extra.get("warnings", [])) + list(rep.sensor.extra.get("warnings", [])),
        },
        "truth": {"K": truth_K.tolist(), "effective_c": rep.effective_c.tolist(),
                  "time_constant_s": float(cfg.reference.sensor_time_constant_s or cfg.sensor.time_constant_s)
                  if cfg.plant == "engine" else float(cfg.sensor.time_constant_s),
                  "delay_s": true_delay_s,
                  "delay_events": true_delay_s * float(cfg.engine.speed_rpm) * int(cfg.engine.n_cyl) / 120.0},
        "paper_table2": {"c_DE": list(PAPER_TABLE2_DE), "c1_RLS": list(PAPER_TABLE2_RLS_C1)},
        "errors": {},
        "timings_s": dict(rep.timings),
    }
    out["identified"]["max_abs_delta_K"] = float(np.max(np.abs(rep.model.K - truth_K)))
    out["identified"]["max_abs_delta_c_vs_effective"] = float(np.max(np.abs(rep.model.c - rep.effective_c)))
    for kind, e in rep.errors.items():
        out["errors"][kind] = {
            "steady_max": e.steady_max, "steady_max_vs_window_mean": e.steady_max_vs_mean,
            "steady_max_exhausting": e.steady_max_exhausting, "overall_max": e.overall_max,
            "settling_cycles": _finite_list(e.settling_cycles),
            "settling_cycles_vs_window_mean": _finite_list(e.settling_cycles_vs_mean),
            "settle_tol": e.settle_tol}
    return out


def _finite_list(x) -> list:
    return [None if not np.isfinite(v) else float(v) for v in np.asarray(x, dtype=float)]


def table(m: dict) -> str:
    """The short table ``afrjax demo`` prints."""
    c, eff, paper = m["identified"]["c"], m["truth"]["effective_c"], m["paper_table2"]["c_DE"]
    rows = ["            " + "  ".join(f"{n:>7}" for n in ("c_1", "c_2", "c_3", "c_4")),
            "paper DE    " + "  ".join(f"{v:7.3f}" for v in paper),
            "afrjax DE   " + "  ".join(f"{v:7.3f}" for v in c[:4]),
            f"{m['plant']} eff.  " + "  ".join(f"{v:7.3f}" for v in eff[:4]),
            "paper RLS c_1 per cylinder: " + ", ".join(f"{v:.3f}" for v in m["paper_table2"]["c1_RLS"])]
    if m["identified"]["c_phase"] is not None:
        rows.append("afrjax RLS c_1 per cylinder: " + ", ".join(f"{r[0]:.3f}" for r in m["identified"]["c_phase"]))
    K, Kt = m["identified"]["K"], m["truth"]["K"]
    rows.append("K identified " + " ".join(f"{v:+.4f}" for v in K) + "   true " + " ".join(f"{v:+.4f}" for v in Kt))
    rows.append(f"sensor: time constant {1e3 * m['identified']['time_constant_s']:.1f} ms "
                f"(true {1e3 * m['truth']['time_constant_s']:.1f}), delay {m['identified']['delay_events']:.2f} events "
                f"(true {m['truth']['delay_events']:.2f})")
    rows.append("estimation on ivct-steps   max steady-state error   vs window mean   settling [cycles]*")
    for kind in ("paper", "augmented", "trivial"):
        if kind not in m["errors"]:
            continue
        e = m["errors"][kind]
        settle = [("-" if s is None else f"{s:.0f}") for s in e["settling_cycles_vs_window_mean"]]
        rows.append(f"  {kind:<24} {100 * e['steady_max']:10.2f} %        {100 * e['steady_max_vs_window_mean']:8.2f} %"
                    f"     {' '.join(settle)}")
    rows.append("  (trivial: every cylinder = the sensor's window mean, the pattern ignored;")
    rows.append("  * per step, to within 1 % of each cylinder's steady level; '-': never. The per-event")
    rows.append("   truth scatters from cycle to cycle on the reference engine, hence the two error columns.)")
    return "\n".join(rows)


def write_figures(rep, cfg, run_dir) -> list[str]:
    """Fig. 5 analogue, identification fit and sensor-step fit into ``run_dir``; their names."""
    import jax
    import numpy as np

    from ..observer.estimate import true_cylinder_afr
    from ..plant.event_model import simulate
    from ..report.figures import close, estimation_figure, model_fit_figure

    names = []
    ivct = rep.logs["ivct-steps"]
    ivo = true_cylinder_afr(ivct.ivo_duration_deg, ivct.cylinder, ivct.n_cyl)  # latest duration per cylinder
    fig = estimation_figure(ivct.time_s, true_cylinder_afr(ivct.afr_cylinder, ivct.cylinder, ivct.n_cyl),
                            {"paper observer": rep.estimates["paper"].afr_est,
                             "augmented observer": rep.estimates["augmented"].afr_est},
                            ivct.firing_order, ivo=ivo,
                            title=f"Fig. 5 analogue on the {cfg.plant} plant: valve-closing steps, "
                                  f"identified parameters")
    names.append(run_dir.savefig(fig, "fig5_estimation.png").name)
    close(fig)
    sim = jax.jit(simulate, static_argnames=("discretisation", "max_delay_events"))
    for key, params, title, fname, tmax in (
            ("identification", rep.model, "Identification sets: sensor against the identified model",
             "identification_fit.png", 6.0),
            ("sensor-step", rep.sensor, "Sensor-step test: sensor against the identified sensor model",
             "sensor_step_fit.png", None)):
        log = rep.logs[key]
        pred = np.asarray(sim(params.event_model_params(list(cfg.engine.airflow_coeffs), cfg.engine.airflow_speed_rpm),
                              log.inputs(), discretisation=params.discretisation,
                              max_delay_events=cfg.sensor.max_delay_events).afr_sensor)
        fig = model_fit_figure(log.time_s, log.afr_sensor, pred, title=title, sets=log.set, max_time_s=tmax)
        names.append(run_dir.savefig(fig, fname).name)
        close(fig)
    return names
