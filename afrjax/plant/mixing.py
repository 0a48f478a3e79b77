"""Exhaust-gas mixing at the junction (paper eqs. 1-2) and the sum-c = 1 parametrisation.

``L_mix(k) = sum_j c_j L_ev(k - j + 1)``, j = 1..n_taps, where ``L_ev(k)`` is the A/F of the
cylinder exhausting at event k. Mass conservation requires ``sum c = 1``; without it
``(c, 1 + K)`` can be scaled against each other without changing the output.
:func:`taps_from_stick` maps a box ``[0, 1]^(n_taps-1)`` one to one onto the simplex, so a
box-bounded optimiser can never leave ``sum c = 1, c >= 0``.
"""
from __future__ import annotations

import jax.numpy as jnp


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
    """Stick-breaking: fractions ``s`` in [0, 1], shape (n_taps-1,) -> taps c, sum 1.

    ``c_1 = s_1``, ``c_j = s_j prod_{i<j} (1 - s_i)``, ``c_n = prod (1 - s_i)``.
    """
    s = jnp.asarray(s)
    taps, remaining = [], jnp.ones((), s.dtype)
    for j in range(s.shape[-1]):  # a few taps: unrolled products, no scan or window kernel
        taps.append(s[j] * remaining)
        remaining = remaining * (1.0 - s[j])
    return jnp.stack(taps + [remaining])


def stick_from_taps(c):
    """Inverse of :func:`taps_from_stick` for taps with ``sum c = 1``, ``c >= 0``."""
    c = jnp.asarray(c)
    remaining = 1.0 - jnp.concatenate([jnp.zeros(1, c.dtype), jnp.cumsum(c)[:-2]])
    return jnp.where(remaining > 0, c[:-1] / jnp.where(remaining > 0, remaining, 1.0), 0.0)


def taps_response(c, z):
    """Mixing transfer function ``M(z) = sum_j c_j z^-(j-1)`` at complex ``z`` (any shape)."""
    c = jnp.asarray(c)
    powers = jnp.arange(c.shape[0])
    return jnp.sum(c * jnp.asarray(z)[..., None] ** (-powers), axis=-1)
