"""Gradient polish from the DE best: Levenberg-Marquardt on the residuals.

DE finds the basin; the objective is a sum of squares of a smooth model, so a damped
Gauss-Newton method (Levenberg-Marquardt, Marquardt's diagonal scaling) converges
quadratically from there. The Jacobian comes from ``jax.jacfwd`` through the
differentiable model (a few parameters, many residuals: forward mode is the cheap one).
Each step is projected onto the unit cube; a step that does not lower the sum of squares
(or is not finite) is rejected and the damping raised. A fixed number of steps runs in
``lax.scan``, so the polish is one compiled call, vmapped over a batch of runs.
"""
from __future__ import annotations

from functools import partial
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp


class PolishResult(NamedTuple):
    """**Fields:** ``u``: shape (..., D), the polished point; ``cost``: shape (..., steps + 1),
    the sum of squared residuals before and after each step."""

    u: jax.Array
    cost: jax.Array


def _sumsq(r):
    c = jnp.sum(r * r)
    return jnp.where(jnp.isfinite(c), c, jnp.inf)


def levenberg_marquardt(residual_fn: Callable, u0, data, *, steps: int = 30,
                        damping: float = 1e-3) -> PolishResult:
    """Minimise ``sum residual_fn(u, data)**2`` over the unit cube from ``u0``.

    **Arguments:** ``residual_fn(u, data) -> r`` (shape (M,)); ``u0``: shape (D,);
    ``steps``: static number of steps; ``damping``: initial damping factor.

    **Returns:** :class:`PolishResult` (``u`` shape (D,), ``cost`` shape (steps + 1,)).
    """
    res = lambda u: residual_fn(u, data)
    jac = jax.jacfwd(res)
    u0 = jnp.clip(u0, 0.0, 1.0)

    def step(carry, _):
        u, cost, lam = carry
        r = res(u)
        J = jac(u)
        A = J.T @ J
        g = J.T @ r
        dA = jnp.diag(A)
        scale = dA + 1e-12 * jnp.max(dA) + jnp.finfo(dA.dtype).tiny
        delta = jnp.linalg.solve(A + lam * jnp.diag(scale), -g)
        u_new = jnp.clip(u + delta, 0.0, 1.0)
        cost_new = _sumsq(res(u_new))
        ok = cost_new < cost
        u = jnp.where(ok, u_new, u)
        cost = jnp.where(ok, cost_new, cost)
        lam = jnp.clip(jnp.where(ok, lam / 3.0, lam * 4.0), 1e-12, 1e12)
        return (u, cost, lam), cost

    cost0 = _sumsq(res(u0))
    init = (u0, cost0, jnp.asarray(damping, u0.dtype))
    (u, _, _), costs = jax.lax.scan(step, init, None, length=steps)
    return PolishResult(u, jnp.concatenate([cost0[None], costs]))


@partial(jax.jit, static_argnames=("residual_fn", "steps"))
def polish_batch(residual_fn: Callable, u0, data, *, steps: int = 30) -> PolishResult:
    """:func:`levenberg_marquardt` vmapped over a batch (leading axis of ``u0`` and ``data``)."""
    return jax.vmap(lambda u, d: levenberg_marquardt(residual_fn, u, d, steps=steps))(u0, data)
