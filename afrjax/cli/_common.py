"""Helpers shared by the commands."""
from __future__ import annotations

import argparse

from omegaconf import DictConfig


def add_overrides(p: argparse.ArgumentParser) -> None:
    p.add_argument("overrides", nargs="*", metavar="key=value",
                   help="config overrides, anywhere on the line, e.g. sensor.noise_std=0 "
                        "engine.speed_rpm=2000")


def add_force(p: argparse.ArgumentParser) -> None:
    p.add_argument("--force", action="store_true", help="overwrite an existing output file")


def setup(overrides) -> DictConfig:
    """Load the config and set up JAX (precision, persistent compilation cache)."""
    from .._jax import enable_compilation_cache, set_precision
    from ..config import load_config

    cfg = load_config(overrides)
    set_precision(cfg.precision)
    enable_compilation_cache()
    return cfg
