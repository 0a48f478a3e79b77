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

from .. import config as _config
from ..errors import AfrjaxError
from .sharding import batch_mesh, pad_batch, per_device, shard_batch

STRATEGIES = _config.IDENTIFY_STRATEGIES
SAMPLERS = _config.IDENTIFY_SAMPLERS


_IDC = _config.defaults(_config.IdentifyConfig)  # one source: the config's identify.* fields
#: DESettings field -> identify.* key (their defaults and ranges)
_DE_KEYS = {"population_size": "population_size", "generations": "generations",
            "chunk_generations": "chunk_generations", "strategy": "strategy",
            "differential_weight": "differential_weight", "crossover_rate": "crossover_rate",
            "sampler": "de_sampler"}


@dataclass(frozen=True)
class DESettings:
    """DE settings (static, hashable); defaults and ranges are those of ``identify.*``
    (:class:`afrjax.config.IdentifyConfig`).

    **Fields:** ``population_size`` (>= 4), ``generations``, ``chunk_generations``
    (generations per compiled scan), ``strategy`` (``"rand1"`` or ``"best1"``),
    ``differential_weight`` (F), ``crossover_rate`` (CR), ``sampler`` (``"fast"``: evosax's
    DE with an O(P) ``ask``; ``"evosax"``: evosax's own ``ask``).
    """

    population_size: int = _IDC["population_size"]
    generations: int = _IDC["generations"]
    chunk_generations: int = _IDC["chunk_generations"]
    strategy: str = _IDC["strategy"]
    differential_weight: float = _IDC["differential_weight"]
    crossover_rate: float = _IDC["crossover_rate"]
    sampler: str = _IDC["de_sampler"]

    def check(self) -> "DESettings":
        for name, key in _DE_KEYS.items():
            msg = _config.check_value(f"identify.{key}", getattr(self, name))
            if msg:
                raise AfrjaxError(f"DE settings: {name} (identify.{key}) {msg}")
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


_INIT_TAG = 2**31 - 1  # fold_in tag of the initial population (no generation reaches it)


def _initial_state(algo, words, params, dtype):
    """The initial state from a random population, not yet evaluated (fitness +inf).

    ``words``: uint32, shape (P, >= D); the population is ``words[:, :D] / 2^32``.
    """
    P, D = algo.population_size, algo.num_dims
    pop = words[:, :D].astype(dtype) * (2.0 ** -32)
    return algo.init(jax.random.PRNGKey(0), pop, jnp.full(P, jnp.inf, dtype), params)


def _words_per_member(algo) -> int:
    return max(getattr(algo, "ask_words", 0), algo.num_dims)


@lru_cache(maxsize=None)
def _state_shapes(batch: int, *, dim, population_size, sampler, dtype):
    """Shapes of the batched DE state (traced once per batch size; nothing is compiled)."""
    algo = _algorithm(dim, population_size, sampler, dtype)
    words = jax.ShapeDtypeStruct((batch, population_size, _words_per_member(algo)), jnp.uint32)
    hyper = jax.ShapeDtypeStruct((4,), dtype)
    return jax.eval_shape(jax.vmap(lambda w, h: _initial_state(
        algo, w, _algo_params(algo, h), dtype), (0, None)), words, hyper)


@lru_cache(maxsize=8)
def _zero_states(batch: int, mesh, **static):
    """A placeholder batched state on ``mesh`` (the first chunk replaces it by the initial
    population); cached, since no call donates or changes it."""
    shapes = _state_shapes(batch, **static)
    return shard_batch(jax.tree.map(lambda s: np.zeros(s.shape, s.dtype), shapes), mesh)


@partial(jax.jit, static_argnames=("fitness_fn", "dim", "population_size", "sampler", "chunk", "dtype",
                                   "mesh"))
def _de_chunk(states, keys, data, start, hyper, *, fitness_fn, dim, population_size, sampler,
              chunk, dtype, mesh=None):
    """``chunk`` generations from ``start``. At ``start == 0`` the state is the random initial
    population, and generation 0 evaluates it (``tell`` of the population itself replaces
    every +inf member): the initialisation and the fitness appear once in one program."""
    algo = _algorithm(dim, population_size, sampler, dtype)
    params = _algo_params(algo, hyper)
    gens = start + jnp.arange(chunk)

    fast = hasattr(algo, "ask_from_bits")
    W = _words_per_member(algo)

    prepare = getattr(fitness_fn, "prepare", None)

    def one(state, key, d):
        if prepare is not None:  # per-run precomputation, once per chunk (not per generation)
            d = prepare(d)
        # Random bits are the expensive part on CPU (each threefry call is a rolled loop):
        # one key per generation and one for the initial population by one fold_in, then
        # every generation's words (and the population's) by one bits call.
        keys = jax.vmap(lambda g: jax.random.fold_in(key, g))(
            jnp.concatenate([gens, jnp.full((1,), _INIT_TAG, gens.dtype)]))
        words = jax.vmap(lambda k: jax.random.bits(k, (population_size, W), jnp.uint32))(keys)
        init = _initial_state(algo, words[-1], params, dtype)
        state = jax.tree.map(lambda a, b: jnp.where(start == 0, a, b), init, state)
        gen_keys = keys[:-1]
        draws = words[:-1, :, :algo.ask_words] if fast else gen_keys

        def step(state, g, k_gen, draw):
            if fast:
                pop = algo.ask_from_bits(draw, state, params)
            else:
                pop, state = algo.ask(draw, state, params)
            pop = jnp.where(g == 0, state.population, clip_unit(pop))
            f = finite_or_inf(jax.vmap(fitness_fn, (0, None))(pop, d))
            return algo.tell(k_gen, pop, f, state, params)[0]

        def generation(state, xs):
            g, k_gen, draw = xs
            new = step(state, g, k_gen, draw)
            # the last chunk may run past the end (a select: on CPU a lax.cond per
            # generation costs more than the generation)
            active = g < hyper[3]
            state = jax.tree.map(lambda a, b: jnp.where(active, a, b), new, state)
            return state, state.best_fitness

        return jax.lax.scan(generation, state, (gens, gen_keys, draws))

    # each device runs its own shard of the independent runs (left to the partitioner,
    # two CPU devices were slower than one)
    return per_device(jax.vmap(one), mesh)(states, keys, data)


def _progress(total: int, desc: str, enabled: bool):
    if not enabled:
        return None
    from tqdm.auto import tqdm

    return tqdm(total=total, desc=desc, unit="gen", leave=False, dynamic_ncols=True)


def run_de(fitness_fn: Callable, keys, data, dim: int, settings: DESettings, *,
           dtype=None, progress: bool = False, desc: str = "DE", mesh=None,
           to_host: bool = True) -> DEResult:
    """A batch of independent DE runs in one compiled call, sharded over devices.

    Generation 1 is the evaluation of the random initial population; each later one is a
    DE step (``ask``, clip, evaluate, ``tell``).

    **Arguments:**
    - ``fitness_fn(u, d) -> f``: fitness of one candidate ``u`` (shape (D,), unit cube) on
      one batch entry's data ``d``; lower is better. Must be hashable and stable (a
      module-level function or a cached closure) so that compiled code is reused. If it
      has an attribute ``prepare(d) -> d2``, that runs once per run and chunk, before the
      generations, and the fitness sees ``d2`` (for work that does not depend on ``u``).
    - ``keys``: shape (B, 2), one PRNG key per run.
    - ``data``: a pytree whose leaves have leading axis B (one entry per run).
    - ``dim``: D; ``settings``: :class:`DESettings`.
    - ``progress``: show a tqdm bar (generation, best fitness over the batch).
    - ``mesh``: a one-dimensional device mesh (default: all devices).
    - ``to_host``: ``False`` leaves the results on the devices (jax arrays, sharded like
      the batch), so a polish can start from them without a round trip through the host.

    **Returns:** :class:`DEResult` with leading axis B (numpy arrays unless ``to_host`` is
    ``False``).
    """
    settings.check()
    dtype = jnp.dtype(dtype if dtype is not None else jnp.result_type(float))
    if np.ndim(keys) != 2:
        raise AfrjaxError(f"run_de needs one key per run, shape (B, 2); got {np.shape(keys)}")
    mesh = batch_mesh(batch_size=np.shape(keys)[0]) if mesh is None else mesh
    (keys_p, data_p), n = pad_batch((keys, data), mesh.devices.size)
    chunk = settings.chunk
    hyper = _hyper(settings, dtype)
    static = dict(dim=dim, population_size=settings.population_size, sampler=settings.sampler,
                  dtype=dtype)
    states = _zero_states(int(np.shape(keys_p)[0]), mesh, **static)
    keys_p, data_p = shard_batch((keys_p, data_p), mesh)
    static.update(fitness_fn=fitness_fn, chunk=chunk)
    n_chunks = -(-settings.generations // chunk)
    bar = _progress(settings.generations, desc, progress)
    history = []
    try:
        for i in range(n_chunks):
            states, hist = _de_chunk(states, keys_p, data_p, np.int32(i * chunk), hyper, mesh=mesh,
                                     **static)
            history.append(hist)
            if bar is not None:
                bar.update(min(chunk, settings.generations - i * chunk))
                bar.set_postfix(best=f"{np.min(np.asarray(states.best_fitness)[:n]):.4g}")
    finally:
        if bar is not None:
            bar.close()
    out = (states.best_solution, states.best_fitness, states.population, states.fitness)
    if not to_host:
        hist = history[0] if len(history) == 1 else jnp.concatenate(history, axis=1)
        cut = (lambda x: x) if n == np.shape(keys_p)[0] else (lambda x: x[:n])
        out = [cut(x) for x in out]
        return DEResult(out[0], out[1], cut(hist)[:, :settings.generations], out[2], out[3])
    out, history = jax.device_get((out, history))  # one transfer
    hist = np.concatenate(history, axis=1)[:n, :settings.generations]
    out = [np.asarray(x)[:n] for x in out]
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
