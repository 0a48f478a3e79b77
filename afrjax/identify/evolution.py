"""Differential evolution through evosax, batched over seeds and data sets.

One DE run (Storn & Price 1997; the paper's eqs. 18-20) searches the unit cube ``[0, 1]^D``
with :class:`evosax.algorithms.DifferentialEvolution` (by default a subclass whose ``ask``
draws the distinct member indices in O(P) instead of O(P^2)): the fitness is vmapped over the
population; evosax has no bounds, so every candidate from ``ask`` is clipped to the cube
and the clipped population is what ``tell`` sees; a non-finite fitness becomes ``+inf``
before ``init`` and ``tell`` (otherwise ``argmin`` would pick a NaN member as the elite).

Strategies: ``"rand1"`` -- DE/rand/1/bin, the paper's eq. 18 (evosax ``elitism=False``);
``"best1"`` -- DE/best/1/bin (evosax's default, ``elitism=True``).

:func:`run_de` runs a batch of independent searches (any mix of seeds and data sets, one
key and one data pytree per batch entry) in one compiled call, vmapped and sharded over all
devices, generations in ``lax.scan`` chunks so that a progress bar can show the generation
and the best fitness.
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache, partial
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ..errors import AfrjaxError
from .sharding import batch_mesh, pad_batch, shard_batch

STRATEGIES = ("rand1", "best1")
SAMPLERS = ("fast", "evosax")


@dataclass(frozen=True)
class DESettings:
    """DE settings (static, hashable).

    **Fields:** ``population_size`` (>= 4), ``generations``, ``chunk_generations``
    (generations per compiled scan), ``strategy`` (``"rand1"`` or ``"best1"``),
    ``differential_weight`` (F), ``crossover_rate`` (CR), ``sampler`` (``"fast"``: evosax's
    DE with an O(P) ``ask``; ``"evosax"``: evosax's own ``ask``).
    """

    population_size: int = 64
    generations: int = 300
    chunk_generations: int = 50
    strategy: str = "rand1"
    differential_weight: float = 0.7
    crossover_rate: float = 0.9
    sampler: str = "fast"

    def check(self) -> "DESettings":
        if self.population_size < 4:
            raise AfrjaxError(f"DE needs a population of at least 4, got {self.population_size}")
        if self.generations < 1 or self.chunk_generations < 1:
            raise AfrjaxError(f"DE needs at least one generation per chunk and in all, got "
                              f"generations={self.generations}, chunk={self.chunk_generations}")
        if self.strategy not in STRATEGIES:
            raise AfrjaxError(f"unknown DE strategy {self.strategy!r}; known: {', '.join(STRATEGIES)}")
        if not 0.0 < self.differential_weight <= 2.0:
            raise AfrjaxError(f"DE differential weight F must lie in (0, 2], got {self.differential_weight}")
        if self.sampler not in SAMPLERS:
            raise AfrjaxError(f"unknown DE sampler {self.sampler!r}; known: {', '.join(SAMPLERS)}")
        if not 0.0 <= self.crossover_rate <= 1.0:
            raise AfrjaxError(f"DE crossover rate CR must lie in [0, 1], got {self.crossover_rate}")
        return self

    @property
    def chunk(self) -> int:
        return min(self.chunk_generations, self.generations)

    @classmethod
    def from_config(cls, idc) -> "DESettings":
        return cls(int(idc.population_size), int(idc.generations), int(idc.chunk_generations),
                   str(idc.strategy), float(idc.differential_weight), float(idc.crossover_rate),
                   str(idc.de_sampler)).check()


class DEResult(NamedTuple):
    """Result of a batch of DE runs.

    **Fields:** ``best_u``: shape (B, D), best point of each run (unit cube);
    ``best_fitness``: shape (B,); ``history``: shape (B, generations), the best fitness
    after each generation; ``population``: shape (B, P, D) and ``fitness``: shape (B, P),
    the final population.
    """

    best_u: np.ndarray
    best_fitness: np.ndarray
    history: np.ndarray
    population: np.ndarray
    fitness: np.ndarray


def distinct_indices(key, population_size: int, member, base=None):
    """Three indices ``(r1, r2, r3)`` in ``0 .. P-1``, distinct and all different from
    ``member``, drawn uniformly in O(1) (``r1 = base`` when ``base`` is given).

    Each index is drawn from the remaining count and shifted past the excluded ones in
    ascending order, so no sorting of the population and no rejection is needed.
    """
    P = population_size
    k1, k2, k3 = jax.random.split(key, 3)

    def insert(x, excluded):  # the x-th element of 0..P-1 without `excluded` (sorted)
        for e in excluded:
            x = x + (x >= e)
        return x

    r1 = insert(jax.random.randint(k1, (), 0, P - 1), [member])
    if base is not None:
        r1 = base
    lo, hi = jnp.minimum(member, r1), jnp.maximum(member, r1)
    hi = jnp.where(hi == lo, P, hi)  # base == member: only one exclusion
    r2 = insert(jax.random.randint(k2, (), 0, P - 2 + (hi == P)), [lo, hi])
    e = jnp.sort(jnp.stack([member, r1, r2]))
    e = jnp.where(jnp.concatenate([jnp.zeros(1, bool), e[1:] == e[:-1]]), P, e)
    e = jnp.sort(e)
    n_excl = jnp.sum(e < P)
    r3 = insert(jax.random.randint(k3, (), 0, P - n_excl), [e[0], e[1], e[2]])
    return r1, r2, r3


@lru_cache(maxsize=None)
def _make_fast_de():
    from evosax.algorithms import DifferentialEvolution

    class FastDifferentialEvolution(DifferentialEvolution):
        """evosax's DE with an O(P) ``ask``: the same DE/rand/1/bin (or DE/best/1/bin with
        ``elitism``), state, ``init`` and ``tell``; only the three distinct indices per
        member are drawn by :func:`distinct_indices` instead of ``jax.random.choice`` with
        a probability vector (O(P^2) per generation; measured 0.95 vs 0.10 ms per
        generation at P = 64 on this project's 2-core CPU)."""

        def _ask(self, key, state, params):
            P, D = self.population_size, self.num_dims
            F = params.differential_weight
            best = jnp.argmin(state.fitness)
            pop = state.population

            def member(k, i):
                k_idx, k_R, k_r = jax.random.split(k, 3)
                r1, r2, r3 = distinct_indices(k_idx, P, i)
                b1, b2, b3 = distinct_indices(k_idx, P, i, base=best)
                a = jnp.where(params.elitism, b1, r1)
                b = jnp.where(params.elitism, b2, r2)
                c = jnp.where(params.elitism, b3, r3)
                v = pop[a] + F * (pop[b] - pop[c])
                j_rand = jax.random.randint(k_R, (), 0, D)
                mask = (jax.random.uniform(k_r, (D,)) < params.crossover_rate) | (jnp.arange(D) == j_rand)
                return jnp.where(mask, v, pop[i])

            return jax.vmap(member)(jax.random.split(key, P), jnp.arange(P)), state

    return FastDifferentialEvolution


@lru_cache(maxsize=None)
def _algorithm(dim: int, population_size: int, sampler: str, dtype):
    if sampler == "evosax":
        from evosax.algorithms import DifferentialEvolution as cls
    else:
        cls = _make_fast_de()
    return cls(population_size, solution=jnp.zeros(dim, dtype))


def _hyper(settings: DESettings, dtype) -> np.ndarray:
    """The traced DE settings ``[elitism, F, CR, generations]`` (changing them does not
    recompile)."""
    return np.asarray([settings.strategy == "best1", settings.differential_weight,
                       settings.crossover_rate, settings.generations], dtype)


def _algo_params(algo, hyper):
    F = hyper[1]
    return algo.default_params.replace(
        elitism=hyper[0] > 0.5, crossover_rate=hyper[2], differential_weight=F,
        differential_weight_min=F, differential_weight_max=F)


def finite_or_inf(f):
    """Map NaN and -inf/+inf fitness values to ``+inf`` (a failed candidate never wins)."""
    return jnp.where(jnp.isfinite(f), f, jnp.inf)


def clip_unit(population):
    """Clip candidates to the unit cube (evosax's DE has no bounds)."""
    return jnp.clip(population, 0.0, 1.0)


def _initial_state(algo, key, params, population_size: int, dim: int, dtype):
    """A random initial population in the unit cube, not yet evaluated (fitness +inf)."""
    k_pop, k_init = jax.random.split(key)
    pop = jax.random.uniform(k_pop, (population_size, dim), dtype)
    return algo.init(k_init, pop, jnp.full(population_size, jnp.inf, dtype), params)


@lru_cache(maxsize=None)
def _state_shapes(batch: int, *, dim, population_size, sampler, dtype):
    """Shapes of the batched DE state (traced once per batch size; nothing is compiled)."""
    algo = _algorithm(dim, population_size, sampler, dtype)
    keys = jax.ShapeDtypeStruct((batch, 2), jnp.uint32)
    hyper = jax.ShapeDtypeStruct((4,), dtype)
    return jax.eval_shape(jax.vmap(lambda k, h: _initial_state(
        algo, k, _algo_params(algo, h), population_size, dim, dtype), (0, None)), keys, hyper)


@partial(jax.jit, static_argnames=("fitness_fn", "dim", "population_size", "sampler", "chunk", "dtype"))
def _de_chunk(states, keys, data, start, hyper, *, fitness_fn, dim, population_size, sampler,
              chunk, dtype):
    """``chunk`` generations from ``start``. At ``start == 0`` the state is the random initial
    population, and generation 0 evaluates it (``tell`` of the population itself replaces
    every +inf member): the initialisation and the fitness appear once in one program."""
    algo = _algorithm(dim, population_size, sampler, dtype)
    params = _algo_params(algo, hyper)
    gens = start + jnp.arange(chunk)

    def one(state, key, d):
        init = _initial_state(algo, key, params, population_size, dim, dtype)
        state = jax.tree.map(lambda a, b: jnp.where(start == 0, a, b), init, state)

        def generation(state, g):
            k_ask, k_tell = jax.random.split(jax.random.fold_in(key, g))
            pop, new = algo.ask(k_ask, state, params)
            pop = jnp.where(g == 0, state.population, clip_unit(pop))
            f = finite_or_inf(jax.vmap(fitness_fn, (0, None))(pop, d))
            new, _ = algo.tell(k_tell, pop, f, new, params)
            active = g < hyper[3]  # the last chunk may run past the end
            state = jax.tree.map(lambda a, b: jnp.where(active, a, b), new, state)
            return state, state.best_fitness

        return jax.lax.scan(generation, state, gens)

    return jax.vmap(one)(states, keys, data)


def _progress(total: int, desc: str, enabled: bool):
    if not enabled:
        return None
    from tqdm.auto import tqdm

    return tqdm(total=total, desc=desc, unit="gen", leave=False, dynamic_ncols=True)


def run_de(fitness_fn: Callable, keys, data, dim: int, settings: DESettings, *,
           dtype=None, progress: bool = False, desc: str = "DE", mesh=None) -> DEResult:
    """A batch of independent DE runs in one compiled call, sharded over devices.

    Generation 1 is the evaluation of the random initial population; each later one is a
    DE step (``ask``, clip, evaluate, ``tell``).

    **Arguments:**
    - ``fitness_fn(u, d) -> f``: fitness of one candidate ``u`` (shape (D,), unit cube) on
      one batch entry's data ``d``; lower is better. Must be hashable and stable (a
      module-level function or a cached closure) so that compiled code is reused.
    - ``keys``: shape (B, 2), one PRNG key per run.
    - ``data``: a pytree whose leaves have leading axis B (one entry per run).
    - ``dim``: D; ``settings``: :class:`DESettings`.
    - ``progress``: show a tqdm bar (generation, best fitness over the batch).
    - ``mesh``: a one-dimensional device mesh (default: all devices).

    **Returns:** :class:`DEResult` with leading axis B (numpy arrays).
    """
    settings.check()
    dtype = jnp.dtype(dtype if dtype is not None else jnp.result_type(float))
    keys = np.asarray(keys)
    if keys.ndim != 2:
        raise AfrjaxError(f"run_de needs one key per run, shape (B, 2); got {keys.shape}")
    mesh = batch_mesh(batch_size=keys.shape[0]) if mesh is None else mesh
    (keys_p, data_p), n = pad_batch((keys, data), mesh.devices.size)
    chunk = settings.chunk
    hyper = _hyper(settings, dtype)
    static = dict(dim=dim, population_size=settings.population_size, sampler=settings.sampler,
                  dtype=dtype)
    shapes = _state_shapes(int(np.shape(keys_p)[0]), **static)
    zeros = jax.tree.map(lambda s: np.zeros(s.shape, s.dtype), shapes)
    keys_p, data_p, states = shard_batch((keys_p, data_p, zeros), mesh)
    static.update(fitness_fn=fitness_fn, chunk=chunk)
    n_chunks = -(-settings.generations // chunk)
    bar = _progress(settings.generations, desc, progress)
    history = []
    try:
        for i in range(n_chunks):
            states, hist = _de_chunk(states, keys_p, data_p, np.int32(i * chunk), hyper, **static)
            history.append(hist)
            if bar is not None:
                bar.update(min(chunk, settings.generations - i * chunk))
                bar.set_postfix(best=f"{np.min(np.asarray(states.best_fitness)[:n]):.4g}")
    finally:
        if bar is not None:
            bar.close()
    hist = np.concatenate([np.asarray(h) for h in history], axis=1)[:n, :settings.generations]
    out = [np.asarray(x)[:n] for x in (states.best_solution, states.best_fitness,
                                        states.population, states.fitness)]
    return DEResult(out[0], out[1], hist, out[2], out[3])


@partial(jax.jit, static_argnames=("n_data", "n_seeds"))
def batch_keys(key, n_data: int, n_seeds: int):
    """Keys for ``n_data`` data sets x ``n_seeds`` seeds, shape (n_data * n_seeds, 2).

    Seed ``s`` of every data set uses the same key, so a data set's runs do not depend on
    how many other data sets are in the batch.
    """
    return jnp.tile(jax.random.split(key, n_seeds), (n_data, 1))


def repeat_data(data, n_seeds: int):
    """Repeat each data set's entry ``n_seeds`` times along the leading axis (numpy)."""
    return jax.tree.map(lambda x: np.repeat(np.asarray(x), n_seeds, axis=0), data)
