"""Gradient polish from the DE best: Levenberg-Marquardt on the residuals.

DE finds the basin; the objective is a sum of squares of a smooth model, so a damped
Gauss-Newton method (Levenberg-Marquardt, Marquardt's diagonal scaling) converges
quadratically from there. The Jacobian comes from ``jax.jacfwd`` through the
differentiable model (a few parameters, many residuals: forward mode is the cheap one).
Each step is projected onto the unit cube; a step that does not lower the sum of squares
(or is not finite) is rejected and the damping raised. The steps run in a
``lax.while_loop`` up to a maximum, stopped by MINPACK-style tolerances on the cost
reduction and the step length, so the polish is one compiled call, vmapped over a batch of
runs (the batch stops when its last entry has).
"""
from __future__ import annotations

from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp

from .._export import SMALL_PROGRAM_OPTIONS, exported_jit
from .evolution import finite_or_inf
from .sharding import per_device


class PolishResult(NamedTuple):
    """**Fields:** ``u``: shape (..., D), the polished point; ``cost``: shape (..., steps + 1),
    the sum of squared residuals before and after each step (constant after the stop);
    ``n_steps``: shape (...), the steps taken before the stopping rule ended the polish."""

    u: jax.Array
    cost: jax.Array
    n_steps: jax.Array


def _twice(r):
    return r, r


def _sumsq(r):
    return finite_or_inf(jnp.sum(r * r))


def default_tol(dtype) -> float:
    """The default stopping tolerance: ``1e-2 sqrt(eps)`` (1.5e-10 in float64, 3.5e-6 in float32)."""
    return 1e-2 * float(jnp.finfo(dtype).eps) ** 0.5


def levenberg_marquardt(residual_fn: Callable, u0, data, *, steps: int = 30,
                        damping: float = 1e-3, tol: float | None = None, max_steps=None) -> PolishResult:
    """Minimise ``sum residual_fn(u, data)**2`` over the unit cube from ``u0``.

    **Arguments:** ``residual_fn(u, data) -> r`` (shape (M,)); ``u0``: shape (D,);
    ``steps``: static maximum number of steps; ``max_steps``: a lower maximum as a (traced)
    number, or None: ``steps`` (one program for polishes of different lengths);
    ``damping``: initial damping factor;
    ``tol``: the stopping rule (MINPACK's ``ftol``/``xtol`` in one number, default
    :func:`default_tol`): stop once an accepted step lowers the cost by at most
    ``tol * cost``, or a step is shorter than ``tol * (|u| + tol)``, or the cost is 0.

    **Returns:** :class:`PolishResult` (``u`` shape (D,), ``cost`` shape (steps + 1,)).
    """
    res = lambda u: residual_fn(u, data)
    jac_and_res = jax.jacfwd(lambda u: _twice(res(u)), has_aux=True)  # one trace for r and J
    u0 = jnp.clip(u0, 0.0, 1.0)
    tol = default_tol(u0.dtype) if tol is None else float(tol)

    def step(carry):
        i, u, cost, lam, _, costs = carry
        J, r = jac_and_res(u)
        A = J.T @ J
        g = J.T @ r
        dA = jnp.diag(A)
        scale = dA + 1e-12 * jnp.max(dA) + jnp.finfo(dA.dtype).tiny
        delta = jnp.linalg.solve(A + lam * jnp.diag(scale), -g)
        u_new = jnp.clip(u + delta, 0.0, 1.0)
        cost_new = _sumsq(res(u_new))
        ok = cost_new < cost
        small = jnp.linalg.norm(u_new - u) <= tol * (jnp.linalg.norm(u) + tol)
        done = (ok & (cost - cost_new <= tol * cost)) | small | (cost_new == 0) | ~jnp.isfinite(cost)
        u = jnp.where(ok, u_new, u)
        cost = jnp.where(ok, cost_new, cost)
        lam = jnp.clip(jnp.where(ok, lam / 3.0, lam * 4.0), 1e-12, 1e12)
        return i + 1, u, cost, lam, done, costs.at[i + 1].set(cost)

    cost0 = _sumsq(res(u0))
    costs = jnp.full((steps + 1,), cost0)
    init = (jnp.int32(0), u0, cost0, jnp.asarray(damping, u0.dtype), jnp.asarray(False), costs)
    limit = steps if max_steps is None else jnp.minimum(max_steps, steps)
    # a while loop: under vmap it runs until every batch entry has stopped
    n, u, cost, _, _, costs = jax.lax.while_loop(lambda c: (c[0] < limit) & ~c[4], step, init)
    costs = jnp.where(jnp.arange(steps + 1) > n, cost, costs)  # constant after the stop
    return PolishResult(u, costs, n)


@exported_jit(static_argnames=("residual_fn", "steps", "tol", "mesh"), compiler_options=SMALL_PROGRAM_OPTIONS)
def polish_batch(residual_fn: Callable, u0, data, *, steps: int = 30, tol: float | None = None,
                 mesh=None, max_steps=None) -> PolishResult:
    """:func:`levenberg_marquardt` vmapped over a batch (leading axis of ``u0`` and ``data``).

    ``max_steps``: an int32 scalar at most ``steps`` (an argument, not static: polishes of
    different lengths in the program of ``steps``), or None: ``steps``.

    ``mesh``: the device mesh the batch is split over (``"batch"`` axis, as placed by
    :func:`~afrjax.identify.sharding.shard_batch`). With more than one device each runs its
    own shard under ``shard_map``, so every device's while loop stops on its own entries
    (a while loop over the whole sharded batch would need a cross-device reduction of the
    stopping test at every step).
    """
    limits = jnp.full(jnp.shape(u0)[:1], steps if max_steps is None else max_steps, jnp.int32)
    batched = jax.vmap(lambda u, d, n: levenberg_marquardt(residual_fn, u, d, steps=steps, tol=tol, max_steps=n))
    return per_device(batched, mesh)(u0, data, limits)
