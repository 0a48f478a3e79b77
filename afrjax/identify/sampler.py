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
    ``base`` is given (see :func:`with_base`).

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
    r1 = insert(draw(v[0], P - 1), [member])
    lo, hi = jnp.minimum(member, r1), jnp.maximum(member, r1)
    r2 = insert(draw(v[1], P - 2), [lo, hi])
    e0, e1, e2 = _sort3(member, r1, r2)
    r3 = insert(draw(v[2], P - 3), [e0, e1, e2])
    return (r1, r2, r3) if base is None else with_base((r1, r2, r3), base)


def with_base(r, base):
    """``(base, s2, s3)`` from three distinct indices ``r = (r1, r2, r3)`` (all different from
    the member): ``s2, s3`` are ``r1, r2`` with the one equal to ``base`` (if any) replaced by
    ``r3``. If ``r`` is uniform over the ordered distinct triples, ``(s2, s3)`` is uniform over
    the ordered distinct pairs that avoid both the member and ``base`` (each pair is reached
    from ``n - 2`` triples directly and from 2 through the replacement), so DE/best/1 takes
    its indices from the same draw as DE/rand/1 and the draw needs no knowledge of the
    population's best.
    """
    r1, r2, r3 = r
    base = jnp.asarray(base, jnp.int32)
    return base, jnp.where(r1 == base, r3, r1), jnp.where(r2 == base, r3, r2)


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
        about 0.04 ms). The draws that need no state -- each member's three indices, its
        crossover index and crossover draws -- are made for the whole chunk before the
        generations' loop (:meth:`draw_from_bits`); inside the loop only the best member,
        the trial vectors and the mask remain (:meth:`ask_from_draw`)."""

        @property
        def ask_words(self) -> int:
            return 4 + -(-self.num_dims // 2)

        def draw_from_bits(self, bits, dtype):
            """What a generation draws, from random words ``bits`` (uint32, shape
            (P, ask_words); uniforms made in the population's ``dtype``), without the
            population: ``(r, j_rand, cross)``, the three
            distinct indices of each member (int32, shape (P, 3); :func:`indices_from_uniform`),
            its crossover index (shape (P,)) and its crossover draws (uint32 in 0 .. 65535,
            shape (P, D)). Knowing no state, it runs for a whole chunk of generations at once,
            outside the generations' loop: inside it, XLA's CPU backend fused the index
            arithmetic into the trial vectors' gather and repeated it for every coordinate
            (measured here, P = 64, D = 7: about 50 us of a generation's 80)."""
            P, D = self.population_size, self.num_dims
            u = bits[:, :4].astype(dtype) * (2.0 ** -32)  # uniforms in [0, 1)
            r = jnp.stack(jax.vmap(lambda ui, i: indices_from_uniform(ui[:3], P, i))(u, jnp.arange(P)), axis=1)
            j_rand = jnp.minimum(jnp.floor(u[:, 3] * D).astype(jnp.int32), D - 1)
            cross = jnp.stack([(bits[:, 4 + j // 2] >> (16 * (j % 2))) & 0xFFFF for j in range(D)], axis=1)
            return r, j_rand, cross

        def ask_from_draw(self, draw, state, params):
            """The trial population from :meth:`draw_from_bits`'s ``draw`` and the state."""
            r, j_rand, cross = draw
            D = self.num_dims
            F = params.differential_weight
            pop = state.population
            best = jnp.argmin(state.fitness).astype(jnp.int32)
            b = with_base((r[:, 0], r[:, 1], r[:, 2]), best)
            a, bb, c = (jnp.where(params.elitism, y, x) for x, y in zip((r[:, 0], r[:, 1], r[:, 2]), b))
            w = pop[a] + F * (pop[bb] - pop[c])
            mask = (cross.astype(pop.dtype) < params.crossover_rate * 65536.0) | (
                jnp.arange(D)[None, :] == j_rand[:, None])
            return jnp.where(mask, w, pop)

        def ask_from_bits(self, bits, state, params):
            """The trial population from random words ``bits`` (uint32, shape (P, ask_words))."""
            return self.ask_from_draw(self.draw_from_bits(bits, state.population.dtype), state, params)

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
