"""``afrjax demo``: the main job (for now: simulate the identification sets and summarise)."""
from __future__ import annotations

from ._common import add_overrides, setup


def add_parser(sub) -> None:
    p = sub.add_parser("demo", help="run the end-to-end demo",
                       description="Simulate the paper's identification data and summarise it.")
    add_overrides(p)
    p.set_defaults(run=run)


def run(args) -> int:
    from ..data.scenarios import simulate_log
    from .simulate import summary

    cfg = setup(["scenario=identification", *args.overrides])
    log = simulate_log(cfg)
    print(f"afrjax demo: {cfg.engine.name}, {cfg.engine.speed_rpm:g} rpm, plant={cfg.plant}")
    print(summary(log))
    return 0
