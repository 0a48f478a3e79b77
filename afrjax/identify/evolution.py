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

import dataclasses
import time
from dataclasses import dataclass
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from .. import config as _config
from .._export import SMALL_PROGRAM_OPTIONS, exported_jit
from .._jax import array_module, host_arrays
from ..errors import AfrjaxError
from .sampler import SAMPLERS, de_algorithm, words_per_member
from .sharding import batch_mesh, pad_batch, per_device, shard_batch

STRATEGIES = _config.IDENTIFY_STRATEGIES


_IDC = _config.defaults(_config.IdentifyConfig)  # one source: the config's identify.* fields
#: DESettings field -> identify.* key (their defaults and ranges)
_DE_KEYS = {"population_size": "population_size", "generations": "generations",
            "chunk_generations": "chunk_generations", "strategy": "strategy",
            "differential_weight": "differential_weight", "crossover_rate": "crossover_rate",
            "sampler": "de_sampler", "early_stop_rtol": "early_stop_rtol",
            "check_generations": "check_generations"}


_CHECKED: set = set()  # DESettings values that passed check()


@dataclass(frozen=True)
class DESettings:
    """DE settings (static, hashable); defaults and ranges are those of ``identify.*``
    (:class:`afrjax.config.IdentifyConfig`).

    **Fields:** ``population_size`` (>= 4), ``generations``, ``chunk_generations``
    (generations per compiled scan), ``strategy`` (``"rand1"`` or ``"best1"``),
    ``differential_weight`` (F), ``crossover_rate`` (CR), ``sampler`` (``"fast"``: evosax's
    DE with an O(P) ``ask``; ``"evosax"``: evosax's own ``ask``), ``early_stop_rtol``
    (the search's stop once its seeds agree, :func:`afrjax.identify.search.search`; 0: off;
    :func:`run_de` itself stops only where its ``stop`` says so), ``check_generations``
    (after its first chunk, the search checks once every this many generations).
    """

    population_size: int = _IDC["population_size"]
    generations: int = _IDC["generations"]
    chunk_generations: int = _IDC["chunk_generations"]
    strategy: str = _IDC["strategy"]
    differential_weight: float = _IDC["differential_weight"]
    crossover_rate: float = _IDC["crossover_rate"]
    sampler: str = _IDC["de_sampler"]
    early_stop_rtol: float = _IDC["early_stop_rtol"]
    check_generations: int = _IDC["check_generations"]

    def check(self) -> "DESettings":
        if self in _CHECKED:  # checked once per value, not on every run
            return self
        for name, key in _DE_KEYS.items():
            msg = _config.check_value(f"identify.{key}", getattr(self, name))
            if msg:
                raise AfrjaxError(f"DE settings: {name} (identify.{key}) {msg}")
        _CHECKED.add(self)
        return self

    @property
    def chunk(self) -> int:
        return min(self.chunk_generations, self.generations)


class DEResult(NamedTuple):
    """Result of a batch of DE runs.

    **Fields:** ``best_u``: shape (B, D), best point of each run (unit cube);
    ``best_fitness``: shape (B,); ``history``: shape (B, generations), the best fitness
    after each generation; ``population``: shape (B, P, D) and ``fitness``: shape (B, P),
    the final population; ``generations``: how many ran (fewer than the settings' where
    ``stop`` ended the runs).
    """

    best_u: np.ndarray
    best_fitness: np.ndarray
    history: np.ndarray
    population: np.ndarray
    fitness: np.ndarray
    generations: int = 0


class DEHyper(NamedTuple):
    """The DE settings that are traced, not static (changing them does not recompile).

    **Fields** (each shape ()): ``elitism`` (bool: DE/best/1 instead of DE/rand/1),
    ``differential_weight`` (F), ``crossover_rate`` (CR), ``generations`` (the last chunk
    stops there).
    """

    elitism: jax.Array
    differential_weight: jax.Array
    crossover_rate: jax.Array
    generations: jax.Array

    @classmethod
    def of(cls, settings: DESettings, dtype) -> "DEHyper":
        return cls(np.bool_(settings.strategy == "best1"), np.asarray(settings.differential_weight, dtype),
                   np.asarray(settings.crossover_rate, dtype), np.int32(settings.generations))


def _algo_params(algo, hyper: DEHyper):
    F = hyper.differential_weight
    return algo.default_params.replace(
        elitism=hyper.elitism, crossover_rate=hyper.crossover_rate, differential_weight=F,
        differential_weight_min=F, differential_weight_max=F)


def finite_or_inf(f):
    """Map NaN and -inf/+inf fitness values to ``+inf`` (a failed candidate never wins).

    The one owner of that rule: jax arrays (traced or not) stay jax, numpy values stay numpy
    in their own precision."""
    xp = array_module(f)
    return xp.where(xp.isfinite(f), f, xp.inf)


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


def _state_fields(state) -> dict:
    """evosax's DE state as a plain dict of its arrays: what a chunk takes and returns, so
    that a program read back from the export cache needs no evosax to be called."""
    return {f.name: getattr(state, f.name) for f in dataclasses.fields(state)}


#: XLA's CPU backend at optimisation level 1 (of 3) compiles DE's two programs in about half
#: the time and runs them as fast (measured 2026-12-22 on this project's CPU: a chunk of 50
#: generations x 4 runs 1.56 -> 0.63 s to compile, 1.78-2.08 ms against 1.84-1.90 ms a run;
#: one run of 125 generations 1.76-1.80 against 1.73-1.77 ms; the initial states 0.91 -> 0.51 s).
#: A cold ``afrjax identify`` compiles them first. (The Kalman filter, by contrast, ran 2x
#: slower at level 1: it keeps XLA's default.) Both also without the fusion emitters, as the
#: identification's other programs (:data:`~afrjax._export.SMALL_PROGRAM_OPTIONS`).
DE_COMPILE_OPTIONS = {**SMALL_PROGRAM_OPTIONS, "xla_backend_optimization_level": 1}


@exported_jit(static_argnames=("prepare", "dim", "population_size", "sampler", "dtype", "mesh"),
              compiler_options=DE_COMPILE_OPTIONS)
def _de_init(keys, data, hyper: DEHyper, *, prepare, dim, population_size, sampler, dtype, mesh=None):
    """``(states, prepared)``: the random initial populations (not yet evaluated), as the
    dict of arrays a chunk takes (:func:`_state_fields`), and the data ``prepare`` made of
    each run's entry (None for no ``prepare``: pass ``data=None`` then), leading axis B. One small program,
    so that the chunks are one program whatever their start, a warm process needs no
    evosax to make the states, and the preparation runs once per run, not once per chunk."""
    algo = de_algorithm(dim, population_size, sampler, dtype)
    params = _algo_params(algo, hyper)

    def one(key, d):
        words = jax.random.bits(jax.random.fold_in(key, _INIT_TAG), (population_size, words_per_member(algo)),
                                jnp.uint32)
        state = _state_fields(_initial_state(algo, words, params, dtype))
        # strongly typed (evosax's counter starts as a weak 0), as the chunks return them,
        # so that the chunks are one program from the first on
        return {k: jnp.asarray(v, v.dtype) for k, v in state.items()}, (None if prepare is None else prepare(d))

    if prepare is None:  # nothing to prepare: the data stay out of the program
        return per_device(jax.vmap(lambda key: one(key, None)), mesh)(keys)
    return per_device(jax.vmap(one), mesh)(keys, data)


@exported_jit(static_argnames=("fitness_fn", "dim", "population_size", "sampler", "chunk",
                                   "dtype", "mesh"), compiler_options=DE_COMPILE_OPTIONS)
def _de_chunk(states, keys, data, start, hyper: DEHyper, *, fitness_fn, dim, population_size,
              sampler, chunk, dtype, mesh=None):
    """``chunk`` generations from ``start``: ``(states, best fitness per generation)``.

    ``states``: a dict of arrays with leading axis B (:func:`_state_fields`): from
    :func:`_de_init` for the first chunk, where generation 0 evaluates the initial
    population (``tell`` of the population itself replaces every +inf member), then the
    states the previous chunk returned."""
    algo = de_algorithm(dim, population_size, sampler, dtype)
    params = _algo_params(algo, hyper)
    gens = start + jnp.arange(chunk)

    fast = hasattr(algo, "ask_from_draw")
    W = words_per_member(algo)
    state_type = type(jax.eval_shape(lambda: _initial_state(
        algo, jnp.zeros((population_size, W), jnp.uint32), params, dtype)))

    def one(state, key, d):
        # Random bits are the expensive part on CPU (each threefry call is a rolled loop):
        # one key per generation by one fold_in, then every generation's words by one bits
        # call (the initial population's come from the key folded with _INIT_TAG)
        gen_keys = jax.vmap(lambda g: jax.random.fold_in(key, g))(gens)
        words = jax.vmap(lambda k: jax.random.bits(k, (population_size, W), jnp.uint32))(gen_keys)
        state = state_type(**state)
        # the fast sampler's draws need no state: made for the whole chunk before the loop
        draws = (jax.vmap(lambda w: algo.draw_from_bits(w, dtype))(words[:, :, :algo.ask_words]) if fast
                 else gen_keys)

        def step(state, g, k_gen, draw):
            if fast:
                pop = algo.ask_from_draw(draw, state, params)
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
            active = g < hyper.generations
            state = jax.tree.map(lambda a, b: jnp.where(active, a, b), new, state)
            return state, state.best_fitness

        state, best = jax.lax.scan(generation, state, (gens, gen_keys, draws))
        return _state_fields(state), best

    # each device runs its own shard of the independent runs (left to the partitioner,
    # two CPU devices were slower than one)
    return per_device(jax.vmap(one), mesh)(states, keys, data)


#: a DE run shows its progress bar once it has taken this long [s] (tqdm's ``delay``,
#: without the bar's cost on the runs that end before: a later one-log identification took
#: 0.4-0.8 ms longer with the bar made, updated and closed)
PROGRESS_DELAY_S = 0.5


def _progress(total: int, desc: str):
    from tqdm.auto import tqdm

    return tqdm(total=total, desc=desc, unit="gen", leave=False, dynamic_ncols=True)


def run_de(fitness_fn: Callable, keys, data, dim: int, settings: DESettings, *,
           prepare: Callable | None = None, dtype=None, progress: bool = False, desc: str = "DE", mesh=None,
           to_host: bool = True, stop: Callable | None = None) -> DEResult:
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
    - ``prepare(d) -> d2``: optional (hashable like ``fitness_fn``); runs once per run,
      in a program of its own before the first generation, and the fitness sees ``d2`` (for
      work that does not depend on ``u``).
    - ``progress``: show a tqdm bar (generation, best fitness over the batch).
    - ``mesh``: a one-dimensional device mesh (default: all devices).
    - ``to_host``: ``False`` leaves the results on the devices (jax arrays, sharded like
      the batch), so a polish can start from them without a round trip through the host.
    - ``stop(best_u) -> bool``: optional, called after every chunk but the last with the
      runs' best points so far (a jax array, shape (B, D)); ``True`` ends every run there.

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
    hyper = DEHyper.of(settings, dtype)
    static = dict(dim=dim, population_size=settings.population_size, sampler=settings.sampler,
                  dtype=dtype)
    keys_p, data_p = shard_batch((keys_p, data_p), mesh)
    states, prepared = _de_init(keys_p, None if prepare is None else data_p, hyper, prepare=prepare,
                                mesh=mesh, **static)
    data_p = data_p if prepare is None else prepared
    static.update(fitness_fn=fitness_fn, chunk=chunk)
    n_chunks = -(-settings.generations // chunk)
    bar, started = None, time.perf_counter()  # the bar: made once the run has taken PROGRESS_DELAY_S
    history = []
    done = settings.generations
    cut = (lambda x: x) if n == np.shape(keys_p)[0] else (lambda x: x[:n])
    try:
        for i in range(n_chunks):
            states, hist = _de_chunk(states, keys_p, data_p, np.int32(i * chunk), hyper, mesh=mesh,
                                     **static)
            history.append(hist)
            if progress:
                best = np.min(np.asarray(states["best_fitness"])[:n])  # (waits for the chunk)
                if bar is None and time.perf_counter() - started >= PROGRESS_DELAY_S:
                    bar = _progress(settings.generations, desc)
                    bar.update(i * chunk)  # the chunks before it
                if bar is not None:
                    bar.update(min(chunk, settings.generations - i * chunk))
                    bar.set_postfix(best=f"{best:.4g}")
            if stop is not None and i < n_chunks - 1 and stop(cut(states["best_solution"])):
                done = (i + 1) * chunk
                break
    finally:
        if bar is not None:
            bar.close()
    out = tuple(states[k] for k in ("best_solution", "best_fitness", "population", "fitness"))
    if not to_host:
        hist = history[0] if len(history) == 1 else jnp.concatenate(history, axis=1)
        out = [cut(x) for x in out]
        hist = cut(hist) if hist.shape[1] == done else cut(hist)[:, :done]
        return DEResult(out[0], out[1], hist, out[2], out[3], done)
    out, history = host_arrays((out, history))
    hist = np.concatenate(history, axis=1)[:n, :done]
    out = [x[:n] for x in out]
    return DEResult(out[0], out[1], hist, out[2], out[3], done)


@exported_jit(static_argnames=("n_data", "n_seeds"), compiler_options=SMALL_PROGRAM_OPTIONS)
def batch_keys(key, n_data: int, n_seeds: int):
    """Keys for ``n_data`` data sets x ``n_seeds`` seeds, shape (n_data * n_seeds, 2).

    Seed ``s`` of every data set uses the same key, so a data set's runs do not depend on
    how many other data sets are in the batch.
    """
    return jnp.tile(jax.random.split(key, n_seeds), (n_data, 1))


def repeat_data(data, n_seeds: int):
    """Repeat each data set's entry ``n_seeds`` times along the leading axis (numpy)."""
    return jax.tree.map(lambda x: np.repeat(np.asarray(x), n_seeds, axis=0), data)
