"""Exhaust mass-flow pulses of one cylinder over its exhaust-valve opening.

One cycle's exhaust mass leaves a cylinder in two phases, placed in crank angle relative to
that cylinder's exhaust BDC (the angles are those at the junction, i.e. after the runner):

- a **blowdown** pulse from ``blowdown_start_deg`` (exhaust-valve opening, e.g. -40 deg) to
  ``blowdown_end_deg``, shaped like a Beta(2, 3) density (fast rise after the valve opens,
  peak at one third of the pulse, slower decay as the pressures equalise), carrying the
  fraction ``blowdown_fraction`` of the mass;
- a **displacement** phase from ``displacement_start_deg`` to ``displacement_end_deg``
  (about BDC to TDC: the piston pushes the rest out), shaped like a half sine (the piston
  speed), carrying the rest.

:func:`pulse_cdf` is the fraction of the cycle's exhaust mass that has passed by a crank
angle; the mass entering the junction during a crank-angle step is a difference of two
values of it, so a pulse spread over any step grid sums to exactly one.
"""
from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp


class PulseShape(NamedTuple):
    """Shape of one cylinder's exhaust pulse (angles in deg CA after its exhaust BDC).

    **Fields:** ``blowdown_start_deg``, ``blowdown_end_deg``, ``displacement_start_deg``,
    ``displacement_end_deg`` (each start below its end) and ``blowdown_fraction`` in [0, 1];
    every leaf a scalar (or a batch axis).
    """

    blowdown_start_deg: jax.Array
    blowdown_end_deg: jax.Array
    displacement_start_deg: jax.Array
    displacement_end_deg: jax.Array
    blowdown_fraction: jax.Array


def blowdown_cdf(u):
    """CDF of the Beta(2, 3) density ``12 u (1 - u)^2`` on [0, 1] (clipped outside)."""
    u = jnp.clip(u, 0.0, 1.0)
    return u * u * (6.0 - 8.0 * u + 3.0 * u * u)


def displacement_cdf(u):
    """CDF of the half-sine density ``(pi / 2) sin(pi u)`` on [0, 1] (clipped outside)."""
    u = jnp.clip(u, 0.0, 1.0)
    return 0.5 * (1.0 - jnp.cos(jnp.pi * u))


def pulse_cdf(phi_deg, shape: PulseShape):
    """Fraction of one cycle's exhaust mass that has passed by ``phi_deg`` after BDC.

    **Arguments:** ``phi_deg``: crank angle after the exhaust BDC [deg CA], any shape;
    ``shape``: :class:`PulseShape` (scalar leaves).

    **Returns:** the fraction in [0, 1], the shape of ``phi_deg``; 0 before the pulse, 1 after.
    """
    bd = blowdown_cdf((phi_deg - shape.blowdown_start_deg)
                      / (shape.blowdown_end_deg - shape.blowdown_start_deg))
    disp = displacement_cdf((phi_deg - shape.displacement_start_deg)
                            / (shape.displacement_end_deg - shape.displacement_start_deg))
    return shape.blowdown_fraction * bd + (1.0 - shape.blowdown_fraction) * disp

