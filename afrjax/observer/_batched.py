"""Small linear algebra over trailing batch axes, for the Kalman filter's hot loops (private).

States are laid out event-free with the logs *last*: mean (n, *b), cov (n, n, *b), a
reading (*b); a single log has no trailing axes (and vmap adds leading ones as usual).
The products pick their implementation by which operand carries the log axes: a shared
matrix times per-log ones is one matrix product over all logs (``einsum``); for a single
log (or two per-log operands) the sums over the small, static state dimension are
unrolled, which XLA:CPU fuses into a few loops -- a ``dot`` per 5x5 product inside a
scan costs microseconds per event.
"""
from __future__ import annotations

import jax.numpy as jnp


def ex(a, k: int):
    """Append ``k`` singleton axes."""
    return a.reshape(a.shape + (1,) * k) if k > 0 else a


def mm(A, B):
    """``A @ B`` for matrices (n, m[, *b]) and (m, p[, *b]) with or without trailing log axes."""
    ka, kb = A.ndim - 2, B.ndim - 2
    if ka == 0 and kb > 0:
        return jnp.einsum("ij,jk...->ik...", A, B)
    if kb == 0 and ka > 0:
        return jnp.einsum("ij...,jk->ik...", A, B)
    return sum(A[:, j][:, None] * B[j][None] for j in range(A.shape[1]))


def mv(A, x):
    """``A @ x`` for ``A`` (n, m[, *b]) and ``x`` (m[, *b]) -> (n[, *b]): :func:`mm` on a column."""
    return mm(A, x[:, None])[:, 0]


def vdot(h, x):
    """``h . x`` for ``h`` (n[, *b]) and ``x`` (n[, *b])."""
    if h.ndim == 1 and x.ndim > 1:
        return jnp.einsum("j,j...->...", h, x)
    return sum(h[j] * x[j] for j in range(h.shape[0]))


def outer(a, b):
    """``a b^T`` for vectors (n[, *b]) and (m[, *b])."""
    return a[:, None] * b[None, :]


def symmetrize(P):
    """``(P + P^T) / 2`` over the two leading (state) axes: a matrix (n, n) or a batch laid
    out state-first, (n, n, *b)."""
    return 0.5 * (P + jnp.swapaxes(P, 0, 1))
