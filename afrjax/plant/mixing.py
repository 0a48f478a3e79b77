"""Exhaust-gas mixing at the junction (paper eqs. 1-2) and the sum-c = 1 parametrisation.

``L_mix(k) = sum_j c_j L_ev(k - j + 1)``, j = 1..n_taps, where ``L_ev(k)`` is the A/F of the
cylinder exhausting at event k. Mass conservation requires ``sum c = 1``; without it
``(c, 1 + K)`` can be scaled against each other without changing the output.
:func:`taps_from_stick` maps a box ``[0, 1]^(n_taps-1)`` one to one onto the simplex, so a
box-bounded optimiser can never leave ``sum c = 1, c >= 0``.

**Mixing by mass** (``mixing="mass"``, :data:`MIXINGS`): a junction mixes gas, not ratios.
With tap ``c_j`` the share of the pulse ``j - 1`` events back in the mixture's *mass*
balance, the mixture is ``sum_j c_j m_air,j / sum_j c_j m_fuel,j``: the A/F of each pulse
weighted by its fuel, ``w_j = c_j m_fuel,j / sum_i c_i m_fuel,i``
(:func:`fuel_weighted_taps`). Where the pulses in the window carry the same fuel the two
are equal; where the cylinders' fuel differs (a conventional engine's per-cylinder fuel
trims, every difference of the charge path), ``mixing="afr"`` -- the paper's arithmetic mean
of the A/F -- is off to first order in the fuel spread, and the identification magnifies
it by the inverse of the pattern's visibility at the sensor (README, *Conventional
engines*). The fuel is the logged one: the weights are known inputs, so the observers stay
linear in the cylinders' A/F (a time-varying measurement row).
"""
from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from .._jax import array_module
from ..errors import check_choice

#: "mass": the mixture's A/F is sum c_j m_air,j / sum c_j m_fuel,j (the default); "afr":
#: sum c_j L_j (the paper's eqs. 1-2), equal where the pulses' fuel is equal
MIXINGS = ("mass", "afr")


#: where the charge deviation ``K_i`` sits, for mixing by mass: "air" (the cylinder's air is
#: ``(1 + K_i)`` times the nominal, its fuel the logged one: valves, ports) or "fuel" (the
#: air is the nominal, the fuel delivered ``fuel / (1 + K_i)``: injectors). The cylinder's A/F
#: is the same; the pulse's weight in the mixture is its fuel
DEVIATIONS = ("air", "fuel")


def check_mixing(mixing: str) -> str:
    return check_choice(mixing, MIXINGS, "mixing")


def check_deviation(deviation: str) -> str:
    return check_choice(deviation, DEVIATIONS, "deviation side")


def fuel_weighted_taps(c, fuel_back_mg):
    """The taps of mixing by mass as weights on the pulses' A/F: ``w_j = c_j f_j / sum_i c_i f_i``.

    **Arguments:** ``c``: shape (..., n_taps); ``fuel_back_mg``: shape (..., n_taps), the
    fuel of the pulse ``j`` events back (``j = 0 .. n_taps-1``) [mg]; broadcast; numpy or
    jax arrays (the result is of their kind).
    **Returns:** shape (..., n_taps), ``sum w = 1``; ``w = c`` where the fuel is equal.
    """
    cf = c * fuel_back_mg
    return cf / cf.sum(axis=-1, keepdims=True)


def fuel_is_common(fuel_mg, *, rtol: float = 1e-12) -> bool:
    """Whether every value of ``fuel_mg`` (any shape; NaN-free) is the same to ``rtol``: then
    mixing by mass and by A/F are one model."""
    f = np.asarray(fuel_mg, dtype=float).reshape(1, -1)
    return bool(fuel_is_common_by_row(f, np.ones(f.shape, bool), rtol=rtol)[0])


def fuel_is_common_by_row(fuel_mg, used, *, rtol: float = 1e-12) -> np.ndarray:
    """:func:`fuel_is_common` of each row of ``fuel_mg`` (shape (n, m)) over its entries
    where ``used`` (same shape) holds, in one pass (e.g. each steady set's phases); a row
    with none used is common. **Returns:** shape (n,), bool."""
    f, used = np.asarray(fuel_mg, dtype=float), np.asarray(used, bool)
    if f.shape[1] == 0:
        return np.ones(f.shape[0], bool)
    first = f[np.arange(f.shape[0]), np.argmax(used, axis=1)][:, None]  # each row's first used value
    return np.all(~used | (np.abs(f - first) <= rtol * np.abs(first)), axis=1)


def mix(c, afr_events):
    """Causal mixing of a sequence of event A/F values.

    **Arguments:** ``c``: shape (n_taps,); ``afr_events``: shape (n,), the A/F of the
    exhausting cylinder at events ``0..n-1``.

    **Returns:** shape (n - n_taps + 1,): ``L_mix`` at events ``n_taps-1 .. n-1``.
    """
    c = jnp.asarray(c)
    n_taps = c.shape[0]
    n = afr_events.shape[0]
    out = jnp.zeros(n - n_taps + 1, dtype=jnp.result_type(c, afr_events))
    for j in range(n_taps):  # static, small
        out = out + c[j] * afr_events[n_taps - 1 - j: n - j]
    return out


def taps_from_stick(s):
    """Stick-breaking: fractions ``s`` in [0, 1], shape (..., n_taps-1) -> taps c, shape
    (..., n_taps), sum 1 (numpy for host values, else JAX: :func:`afrjax._jax.array_module`).

    ``c_1 = s_1``, ``c_j = s_j prod_{i<j} (1 - s_i)``, ``c_n = prod (1 - s_i)``.
    """
    xp = array_module(s)
    s = xp.asarray(s)
    taps, remaining = [], xp.ones(s.shape[:-1], s.dtype)
    for j in range(s.shape[-1]):  # a few taps: unrolled products, no scan or window kernel
        taps.append(s[..., j] * remaining)
        remaining = remaining * (1.0 - s[..., j])
    return xp.stack(taps + [remaining], axis=-1)


def stick_from_taps(c):
    """Inverse of :func:`taps_from_stick` for taps with ``sum c = 1``, ``c >= 0`` (numpy for
    host values, else JAX: :func:`afrjax._jax.array_module`)."""
    xp = array_module(c)
    c = xp.asarray(c)
    remaining = 1.0 - xp.concatenate([xp.zeros(1, c.dtype), xp.cumsum(c)[:-2]])
    return xp.where(remaining > 0, c[:-1] / xp.where(remaining > 0, remaining, 1.0), 0.0)


def taps_response(c, z):
    """Mixing transfer function ``M(z) = sum_j c_j z^-(j-1)`` at complex ``z`` (any shape)."""
    c = jnp.asarray(c)
    powers = jnp.arange(c.shape[0])
    return jnp.sum(c * jnp.asarray(z)[..., None] ** (-powers), axis=-1)
