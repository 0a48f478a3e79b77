"""Helpers shared by the commands."""
from __future__ import annotations

import argparse
from typing import TYPE_CHECKING

if TYPE_CHECKING:  # omegaconf loads in setup(): --help and --version stay instant
    from omegaconf import DictConfig


def add_overrides(p: argparse.ArgumentParser) -> None:
    p.add_argument("overrides", nargs="*", metavar="key=value",
                   help="config overrides, anywhere on the line, e.g. sensor.noise_std=0 "
                        "engine.speed_rpm=2000")


def add_force(p: argparse.ArgumentParser) -> None:
    p.add_argument("--force", action="store_true", help="overwrite an existing output file")


#: the arguments of any command that name an input file
INPUT_ARGS = ("log", "measurement", "params", "sensor")


def check_out(args):
    """Check ``args.out`` before the work: never an input of the command (also through
    links or ``..``), not existing unless ``--force``, in a writable folder."""
    from ..io import check_writable

    return check_writable(args.out, getattr(args, "force", False),
                          inputs=[getattr(args, a, None) for a in INPUT_ARGS])


def setup(overrides) -> DictConfig:
    """Load the config and set up JAX (precision, persistent compilation cache)."""
    from .._jax import enable_compilation_cache, set_precision
    from ..config import load_config

    cfg = load_config(overrides)
    set_precision(cfg.precision)
    enable_compilation_cache()
    return cfg
