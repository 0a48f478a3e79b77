"""Closed-loop cylinder balancing and imbalance diagnosis on the reference engine.

An engine with a realistic spread (``engine.K`` and injector deviations of a few %) starts
imbalanced and is balanced in closed loop by fuel trims and by the intake-valve durations
(on the falling side of the air-flow peak, 220 deg CA, and on the rising side, 140 deg CA);
the settling time is measured over many seeds (the sensor noise sets it); the gains are
tuned by gradient through the loop; the imbalance monitor is measured on healthy and
faulty engines (thresholds on training seeds, rates on held-back seeds).

    python experiments/balancing.py [key=value ...] [--root DIR]

Experiment settings: ``control.*`` (gains, cycles, tuning, ``control.diagnosis.*``); the
settling statistics use ``control.n_seeds`` keys from ``seed``.
"""
import jax
import numpy as np

from afrjax.config import load_config
from afrjax.control import deviations, format_summary, run_balance, run_batch, summarise
from afrjax.control.diagnosis import diagnosis_study
from afrjax.control.problem import trace_csv
from afrjax.workflows.models import (balance_problem_from_config as balance_problem,
                                     diagnosis_settings_from_config, target_afr_from_config as target_afr,
                                     observer_params_from_config as observer_params)
from afrjax.control.tuning import cost_function, tune_gains
from afrjax.observer.estimate import settling_cycles
from afrjax.report.balance_figures import (balance_figure, diagnosis_figure, settling_figure,
                                           tuning_figure)
from afrjax.report.experiment import run_experiment
from afrjax.report.figures import close

CASES = {
    "fuel": [],
    "valve_falling_side": ["control.actuator=valve"],
    "valve_rising_side": ["control.actuator=valve", "control.ivo_duration_deg=[140,140,140,140]"],
}


def _settling(trace, target, tol):
    dev, imb = deviations(trace, target)
    n = dev.shape[-1]
    settle = np.array([settling_cycles(d, [(0, n)], 1, tol)[0] for d in dev])
    return settle, dev, imb


def _stats(settle, dev, imb, final=10):
    finite = settle[np.isfinite(settle)]
    return {"settling_cycles_median": float(np.median(finite)) if finite.size else None,
            "settling_cycles_p90": float(np.quantile(finite, 0.9)) if finite.size else None,
            "settling_cycles_max": float(finite.max()) if finite.size else None,
            "never_settled": int(np.sum(~np.isfinite(settle))), "n_seeds": int(len(settle)),
            "max_dev_after_max": float(dev[:, -final:].max()),
            "imbalance_after_max": float(imb[:, -final:].max()),
            "max_dev_before": float(dev[:, 0].max())}


def body(cfg, run):
    target = target_afr(cfg)
    tol = cfg.control.settle_tol
    key = jax.random.PRNGKey(cfg.seed)
    k_one, k_seeds, k_tune, k_diag = jax.random.split(key, 4)
    observer = observer_params(cfg)  # once: the effective taps of the reference engine
    out = {"observer": observer[2], "target_afr": target, "cases": {}}
    problems = {}
    for name, extra in CASES.items():
        c = load_config(extra, base=cfg)
        pb = balance_problem(c, observer=observer)
        problems[name] = pb
        trace = run_balance(pb, k_one)
        s = summarise(trace, target, settle_tol=tol)
        print(f"--- {name} ---\n{format_summary(s)}")
        fig = balance_figure(trace, target, settle_tol=tol, actuator=c.control.actuator,
                             start_cycle=c.control.start_cycle,
                             title=f"Closed-loop balancing on the reference engine ({name.replace('_', ' ')})")
        run.savefig(fig, f"balance_{name}.png")
        close(fig)
        run.write_text(f"trace_{name}.csv", trace_csv(trace, c.engine.firing_order))
        entry = {"one_seed": s._asdict(), "commands_final": {
            "ivo_duration_deg": np.asarray(trace.ivo_duration_deg[-1]), "fuel_mg": np.asarray(trace.fuel_mg[-1])}}
        if pb.sides is not None:
            entry["valve_sides"] = {"peak_deg": pb.sides.peak_deg, "min_deg": pb.sides.min_deg,
                                    "max_deg": pb.sides.max_deg, "correction_upper": np.asarray(pb.limits.upper),
                                    "correction_lower": np.asarray(pb.limits.lower)}
        out["cases"][name] = entry
    # settling over seeds, default gains and gradient-tuned ones
    fuel = problems["fuel"]
    seeds = jax.random.split(k_seeds, cfg.control.n_seeds)
    settle, dev, imb = _settling(run_batch(fuel, seeds), target, tol)
    out["seeds_default_gains"] = _stats(settle, dev, imb)
    k = cfg.control
    tune_pb = balance_problem(cfg, observer=observer, n_cycles=k.tune_cycles)
    tuned = tune_gains(tune_pb, jax.random.split(k_tune, k.tune_engines), steps=k.tune_steps,
                       learning_rate=k.tune_learning_rate)
    fig = tuning_figure(tuned.cost, title=f"Gradient tuning through the closed loop ({k.tune_engines} engines, "
                                          f"{k.tune_cycles} cycles)")
    run.savefig(fig, "tuning.png")
    close(fig)
    settle_t, dev_t, imb_t = _settling(run_batch(fuel, seeds, gains=tuned.gains), target, tol)
    held_cost = cost_function(fuel, seeds)
    out["tuning"] = {"cost_per_step": tuned.cost, "gains_default": fuel.gains._asdict(),
                     "gains_tuned": tuned.gains._asdict(),
                     "held_back_cost_default": float(held_cost.value(fuel.gains)),
                     "held_back_cost_tuned": float(held_cost.value(tuned.gains))}
    out["seeds_tuned_gains"] = _stats(settle_t, dev_t, imb_t)
    fig = settling_figure({"default gains": settle, "tuned gains": settle_t},
                          title=f"Settling time to {100 * tol:g} % over {cfg.control.n_seeds} seeds (fuel trims)")
    run.savefig(fig, "settling.png")
    close(fig)
    print(f"settling over {cfg.control.n_seeds} seeds: default {out['seeds_default_gains']}, tuned {out['seeds_tuned_gains']}")
    # the imbalance monitor
    d = k.diagnosis
    diag_pb = balance_problem(cfg, observer=observer, n_cycles=d.n_cycles)
    diag = diagnosis_study(diag_pb, diagnosis_settings_from_config(cfg), k_diag)
    out["diagnosis"] = diag.report
    labels = {k: ("healthy" if k == "healthy" else f"injector fault {k[6:-3]} %") for k in diag.engine_index}
    fig = diagnosis_figure({labels[k]: v for k, v in diag.engine_index.items()}, diag.report["threshold"],
                           title=f"Imbalance monitor: {d.n_engines} engines per group, {d.n_cycles} cycles each")
    run.savefig(fig, "diagnosis.png")
    close(fig)
    print("diagnosis (held-back seeds):", diag.report["held_back"], "threshold", diag.report["threshold"])
    return out


if __name__ == "__main__":
    raise SystemExit(run_experiment(
        "balancing", body, defaults=["plant=engine", "engine.injector_deviation=[0.03,-0.02,0.0,0.04]"]))
