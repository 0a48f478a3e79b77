"""``afrjax balance [--out DIR] [--params PARAMS.json] [key=value ...]``.

Closed-loop cylinder balancing on ``plant=engine`` (the default here; ``plant=event`` for
the event model): the engine of the config starts from its base commands with its own
imbalance (``engine.K``, ``engine.injector_deviation``) and the loop of ``control.*`` balances
it (:mod:`afrjax.control`). The observer uses PARAMS.json when given, else the plant's own
parameters (the reference engine's effective taps). Writes a new run folder (``--out``, or
``runs/balance-<time>``; never an existing one): ``config.yaml``, ``metrics.json``,
``trace.csv`` and ``balance.png``; prints the imbalance before and after and the settling
time in cycles.
"""
from __future__ import annotations


from ._common import add_overrides, setup


def add_parser(sub) -> None:
    p = sub.add_parser("balance", help="balance the cylinders in closed loop",
                       description="Closed-loop cylinder balancing on the reference engine (or the "
                                   "event model): imbalance before and after, settling time.")
    p.add_argument("--out", metavar="DIR", help="new run folder (default: runs/balance-<time>)")
    p.add_argument("--params", metavar="PARAMS.json", help="identified parameters for the observer "
                   "(default: the plant's own: effective taps of the reference engine)")
    add_overrides(p)
    p.set_defaults(run=run)


def run(args) -> int:
    from .._export import seed_key
    from ..control import format_summary, run_balance, summarise
    from ..workflows.models import balance_problem_from_config, target_afr_from_config
    from ..control.problem import trace_csv
    from ..paramsfile import read_params
    from ..report.balance_figures import balance_figure
    from ..report.figures import close
    from ..report.rundir import new_run_dir

    overrides = ["plant=engine", *args.overrides]
    cfg = setup(overrides)
    params = (read_params(args.params, n_cyl=cfg.engine.n_cyl, max_delay_events=cfg.sensor.max_delay_events)
              if args.params else None)
    run_dir = new_run_dir("balance", out=args.out)  # fails before the work if --out is taken
    problem = balance_problem_from_config(cfg, params)
    run_dir.write_config(cfg, overrides)
    trace = run_balance(problem, seed_key(cfg.seed))
    target = target_afr_from_config(cfg)
    summary = summarise(trace, target, settle_tol=cfg.control.settle_tol)
    k = cfg.control
    print(f"afrjax balance: {cfg.engine.name}, {cfg.engine.speed_rpm:g} rpm, plant={cfg.plant}, "
          f"actuator={k.actuator}, target A/F {target:g}, {k.n_cycles} cycles "
          f"(observer: {problem.observer_source})")
    print(format_summary(summary))
    run_dir.write_json("metrics.json", {"summary": summary._asdict(), "target_afr": target,
                                        "observer": problem.observer_source,
                                        "params": args.params, "seed": cfg.seed})
    run_dir.write_text("trace.csv", trace_csv(trace, cfg.engine.firing_order))
    fig = balance_figure(trace, target, settle_tol=k.settle_tol, actuator=k.actuator,
                         start_cycle=k.start_cycle,
                         title=f"Closed-loop balancing ({k.actuator}, plant={cfg.plant}): A/F of every cylinder")
    run_dir.savefig(fig, "balance.png")
    close(fig)
    print(f"afrjax balance: wrote {run_dir.path}")
    return 0
