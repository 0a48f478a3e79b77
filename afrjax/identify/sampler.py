"""The fast DE sampler: evosax's differential evolution with an O(P) ``ask``.

evosax draws DE's three distinct members with ``jax.random.choice`` over a probability
vector (O(P^2) per generation). :func:`indices_from_uniform` draws them from three uniforms
by shifting past the excluded indices, and :func:`de_algorithm` builds the evosax algorithm
(``sampler="fast"``: the subclass with that ``ask``; ``"evosax"``: evosax's own). The driver
that runs generations, seeds and data sets is :mod:`afrjax.identify.evolution`.
"""
from __future__ import annotations

from functools import lru_cache

import jax
import jax.numpy as jnp

from ..config import IDENTIFY_SAMPLERS as SAMPLERS  # the config owns the choices


def _sort3(a, b, c):
    """Three integers in ascending order (a sorting network: no ``sort`` kernel)."""
    lo, hi = jnp.minimum(a, b), jnp.maximum(a, b)
    mid, hi = jnp.minimum(hi, c), jnp.maximum(hi, c)
    return jnp.minimum(lo, mid), jnp.maximum(lo, mid), hi


def indices_from_uniform(v, population_size: int, member, base=None):
    """Three indices ``(r1, r2, r3)`` in ``0 .. P-1``, distinct and all different from
    ``member``, from three uniforms ``v`` (shape (3,), in [0, 1)); ``r1 = base`` when
    ``base`` is given.

    Each index is drawn from the remaining count and shifted past the excluded ones in
    ascending order, so no sorting of the population and no rejection is needed.
    """
    P = population_size

    def draw(x, k):  # uniform integer in 0 .. k-1
        return jnp.minimum(jnp.floor(x * k).astype(jnp.int32), k - 1)

    def insert(x, excluded):  # the x-th element of 0..P-1 without `excluded` (ascending)
        for e in excluded:
            x = x + (x >= e)
        return x

    member = jnp.asarray(member, jnp.int32)
    r1 = insert(draw(v[0], P - 1), [member]) if base is None else jnp.asarray(base, jnp.int32)
    lo, hi = jnp.minimum(member, r1), jnp.maximum(member, r1)
    same = hi == lo  # base == member: only one exclusion
    hi = jnp.where(same, P, hi)
    r2 = insert(draw(v[1], P - 2 + same.astype(jnp.int32)), [lo, hi])
    e0, e1, e2 = _sort3(member, r1, r2)
    # a repeat (member == r1) is pushed past the end, so the exclusions stay ascending
    e1, e2 = jnp.where(e1 == e0, P, e1), jnp.where(e2 == e1, P, e2)
    e0, e1, e2 = _sort3(e0, e1, e2)
    n_excl = (e0 < P).astype(jnp.int32) + (e1 < P).astype(jnp.int32) + (e2 < P).astype(jnp.int32)
    r3 = insert(draw(v[2], P - n_excl), [e0, e1, e2])
    return r1, r2, r3


def distinct_indices(key, population_size: int, member, base=None):
    """:func:`indices_from_uniform` with the three uniforms drawn from ``key``."""
    return indices_from_uniform(jax.random.uniform(key, (3,)), population_size, member, base)


@lru_cache(maxsize=None)
def _make_fast_de():
    from evosax.algorithms import DifferentialEvolution

    class FastDifferentialEvolution(DifferentialEvolution):
        """evosax's DE with a cheap ``ask``: the same DE/rand/1/bin (or DE/best/1/bin with
        ``elitism``), state, ``init`` and ``tell``; only the randomness differs. evosax
        draws the three distinct members with ``jax.random.choice`` over a probability
        vector (O(P^2) per generation) from a key per member. Here each member takes
        :attr:`ask_words` random 32-bit words: three for :func:`indices_from_uniform`, one
        for the crossover index and one per two coordinates for the crossover mask (16
        bits each, so ``CR`` is resolved to 1/65536). Random bits are the expensive part on
        CPU (every threefry call is a rolled loop of its own), so :func:`run_de` draws the
        words for a whole chunk of generations at once (measured on this project's 2-core
        CPU, P = 64, D = 7: 0.95 ms per generation with evosax's ``ask``, 0.15 ms with a key
        per member; with one block per chunk a whole generation, the fitness included, takes
        about 0.04 ms)."""

        @property
        def ask_words(self) -> int:
            return 4 + -(-self.num_dims // 2)

        def ask_from_bits(self, bits, state, params):
            """The trial population from random words ``bits`` (uint32, shape (P, ask_words))."""
            P, D = self.population_size, self.num_dims
            F = params.differential_weight
            best = jnp.argmin(state.fitness)
            pop = state.population
            dtype = pop.dtype
            u = bits[:, :4].astype(dtype) * (2.0 ** -32)  # uniforms in [0, 1)
            half = [(bits[:, 4 + j // 2] >> (16 * (j % 2))) & 0xFFFF for j in range(D)]
            cross = jnp.stack(half, axis=1).astype(dtype) < params.crossover_rate * 65536.0

            def member(ui, i):
                r = indices_from_uniform(ui[:3], P, i)
                b = indices_from_uniform(ui[:3], P, i, base=best)
                a, bb, c = (jnp.where(params.elitism, y, x) for x, y in zip(r, b))
                j_rand = jnp.minimum(jnp.floor(ui[3] * D).astype(jnp.int32), D - 1)
                return a, bb, c, j_rand

            # the indices once per member, not once per coordinate (XLA would otherwise
            # fuse the index arithmetic into the (P, D) update and repeat it D times)
            a, bb, c, j_rand = jax.lax.optimization_barrier(jax.vmap(member)(u, jnp.arange(P)))
            w = pop[a] + F * (pop[bb] - pop[c])
            mask = cross | (jnp.arange(D)[None, :] == j_rand[:, None])
            return jnp.where(mask, w, pop)

        def _ask(self, key, state, params):
            bits = jax.random.bits(key, (self.population_size, self.ask_words), jnp.uint32)
            return self.ask_from_bits(bits, state, params), state

    return FastDifferentialEvolution


@lru_cache(maxsize=None)
def de_algorithm(dim: int, population_size: int, sampler: str, dtype):
    if sampler == "evosax":
        from evosax.algorithms import DifferentialEvolution as cls
    else:
        cls = _make_fast_de()
    """The evosax DE algorithm for ``dim`` coordinates (cached: one object per shape)."""
    return cls(population_size, solution=jnp.zeros(dim, dtype))


def words_per_member(algo) -> int:
    """Random 32-bit words each member takes per generation (and for the initial population)."""
    return max(getattr(algo, "ask_words", 0), algo.num_dims)
