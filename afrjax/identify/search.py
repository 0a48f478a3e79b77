"""The one identification driver: DE from several seeds, polish, best seed, spread.

Every identification in afrjax is a :class:`Problem` -- a fitness and residuals of a search
vector ``u`` in the unit cube on one data pytree -- run by :func:`search` for a batch of
data sets x seeds in one compiled call per step:

1. DE (:func:`~afrjax.identify.evolution.run_de`) from ``n_seeds`` seeds per data set;
2. Levenberg-Marquardt polish (:func:`~afrjax.identify.polish.polish_batch`) of every
   seed's best, its fitness ``100 sqrt((SSE + offset) / n_samples)``;
3. the best seed per data set.

The callers turn ``u`` into their parameters, the spread over seeds (:func:`seed_spread`)
and the Fisher analysis at the best: :func:`afrjax.identify.pipeline.identify_data` (the
event model) and :func:`afrjax.identify.sensor_step.identify_sensor_step` (the sensor from
a step log).
"""
from __future__ import annotations

import time
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ..errors import AfrjaxError
from .evolution import DESettings, batch_keys, finite_or_inf, repeat_data, run_de
from .polish import polish_batch
from .sharding import batch_mesh, sharded_call


class Problem(NamedTuple):
    """A search space and objective (static, hashable: cached closures select compiled code).

    **Fields:** ``fitness(u, d) -> f`` (eq. 17, shape ()); ``residuals(u, d) -> r`` (shape
    (M,), the polish minimises ``sum r^2``); ``prepare(d) -> d2`` or ``None``: per-run work
    that does not depend on ``u``, done once before DE's generations (the fitness then sees
    ``d2``; the residuals always see ``d``).
    """

    fitness: Callable
    residuals: Callable
    prepare: Callable | None = None


class SearchResult(NamedTuple):
    """**Fields:** ``u``: shape (n_data, n_seeds, D), every seed's point after the polish;
    ``fitness``: (n_data, n_seeds) after the polish (non-finite -> ``+inf``); ``fitness_de``:
    (n_data, n_seeds), the DE best; ``best_seed``: (n_data,); ``history``: (n_data, n_seeds,
    generations); ``timings``: ``de_s``, ``polish_s``."""

    u: np.ndarray
    fitness: np.ndarray
    fitness_de: np.ndarray
    best_seed: np.ndarray
    history: np.ndarray
    timings: dict

    def best_u(self) -> np.ndarray:
        """The best seed's point of each data set, shape (n_data, D)."""
        return self.u[np.arange(len(self.best_seed)), self.best_seed]


def seed_spread(names, values) -> dict[str, float]:
    """name -> standard deviation over seeds of ``values`` (shape (n_seeds, len(names)))."""
    spread = np.std(np.asarray(values), axis=0)
    return {nm: float(spread[j]) for j, nm in enumerate(names)}


#: the fewest seeds whose agreement stops DE early: two runs of a small population can meet
#: in one local optimum early on (measured: OpenWAM's identification data, population 32,
#: two seeds agreed at generation 50 on a fit 0.5 % worse than the one generation 80 found)
EARLY_STOP_MIN_SEEDS = 3


#: the early stop's tolerance is at least this many ulp of the search's dtype: float32 fits
#: polished to one optimum have fitnesses about 1e-6 apart (measured: the default 40-set
#: log, four seeds, 1.4e-6 relative at every check), so 1e-9 never stopped a float32
#: search -- the Python API's default precision -- and it ran all its generations (300: a
#: later call 30-48 ms, against 10-12 ms with this floor; measured 2026-12-24)
EARLY_STOP_MIN_ULPS = 64


def early_stop_tolerance(rtol: float, dtype) -> float:
    """The early stop's relative tolerance in ``dtype``: ``rtol``, but not under
    :data:`EARLY_STOP_MIN_ULPS` ulp (7.6e-6 in float32; float64's 1.4e-14 leaves the default
    1e-9 as it is); 0 stays 0 (no early stop)."""
    if rtol <= 0:
        return 0.0
    return max(float(rtol), EARLY_STOP_MIN_ULPS * float(jnp.finfo(dtype).eps))


def agreeing_sets(fitness, u, rtol: float) -> np.ndarray:
    """Which data sets' seeds reached one optimum: ``fitness`` shape (n_data, n_seeds), a
    row within ``rtol`` (relative) of its lowest (non-finite: no), and the points ``u``
    shape (n_data, n_seeds, D) (unit cube) within ``sqrt(rtol)`` of each other in every
    coordinate (a flat valley polishes to one fitness from points that differ); fewer than
    two seeds agree on nothing. **Returns:** shape (n_data,), bool."""
    f = np.asarray(fitness, dtype=float)
    if f.shape[-1] < 2:
        return np.zeros(f.shape[0], bool)
    lo = f.min(axis=-1, keepdims=True)
    spread = np.ptp(np.asarray(u, dtype=float), axis=1)
    return (np.all(np.isfinite(f), axis=-1) & np.all(f - lo <= rtol * np.abs(lo), axis=-1)
            & np.all(spread <= np.sqrt(rtol), axis=-1))


def stalled_sets(fitness, previous, rtol: float) -> np.ndarray:
    """Which data sets' seeds all polish to where they polished at an earlier check:
    ``fitness``, ``previous`` shape (n_data, n_seeds), every seed's within ``rtol``
    (relative) of its previous value, all finite. Each run stayed in its basin between the
    two checks (:func:`search`: ``check_generations`` apart); the seeds may sit in
    different ones (a point with several optima), and more generations of the same runs
    rarely move them. **Returns:** shape (n_data,), bool."""
    f, g = np.asarray(fitness, dtype=float), np.asarray(previous, dtype=float)
    ok = np.isfinite(f) & np.isfinite(g) & (np.abs(f - g) <= rtol * np.abs(g))
    return np.all(ok, axis=-1)


def search(problem: Problem, data, key, *, dim: int, de: DESettings, n_seeds: int,
           polish_steps: int, n_samples, offset=0.0, dtype=None, mesh=None,
           progress: bool = False, desc: str = "DE", start_u=None, polish_size: int | None = None
           ) -> SearchResult:
    """Run ``problem`` on a batch of data sets from ``n_seeds`` seeds each.

    **Arguments:** ``data``: a pytree whose leaves have leading axis n_data (one entry per
    data set); ``key``: PRNG key (seed ``s`` of every data set uses the same key);
    ``dim``: D; ``de``: :class:`DESettings`; ``polish_steps``: LM steps (0: no polish);
    ``n_samples``, ``offset``: shape (n_data,) or scalars, for the polished fitness;
    ``mesh``: device mesh (default: all devices for the batch); ``progress``: a tqdm bar;
    ``start_u``: shape (n_data, D) (every seed from it) or (n_data, n_seeds, D) (each seed
    from its own), or ``None``: no DE, the polish from these points (a neighbouring model's
    optimum; ``fitness_de`` is then the fitness there, ``history`` empty); ``polish_size``:
    the polish runs in the program of this many steps (at least ``polish_steps``, which it
    takes: polishes of different lengths share it), or None: the program of
    ``polish_steps``.

    **Early stop** (``de.early_stop_rtol > 0``, at least :data:`EARLY_STOP_MIN_SEEDS`
    seeds, a polish; the tolerance not under the dtype's rounding,
    :func:`early_stop_tolerance`): after the first DE chunk, and then after each chunk that
    reaches a multiple of ``de.check_generations`` (never after the last chunk), every seed's best so
    far is polished. DE stops where every data set's seeds then reach one optimum
    (:func:`agreeing_sets`) or all polish to where they polished at the check
    ``de.check_generations`` or more generations before (:func:`stalled_sets`: seeds held
    in different basins, a point with several optima), and that polish is the result.
    Independent runs that polish to one optimum would polish to it from later generations
    too; runs that kept their basins for ``de.check_generations`` generations rarely leave
    them. Elsewhere (a run not yet there, still moving) DE goes on, at the cost of that
    polish. ``history`` then has the
    generations that ran (``timings["de_generations"]``).
    """
    if n_seeds < 1:
        raise AfrjaxError(f"n_seeds must be at least 1, got {n_seeds}")
    t0 = time.perf_counter()
    n_data = int(np.shape(jax.tree.leaves(data)[0])[0])
    mesh = batch_mesh(batch_size=n_data * n_seeds) if mesh is None else mesh
    batch = repeat_data(data, n_seeds)
    per_run = lambda x: np.repeat(np.broadcast_to(np.asarray(x, dtype=float), (n_data,)), n_seeds)
    fitness_of = lambda cost: 100.0 * np.sqrt((np.asarray(cost, dtype=float) + per_run(offset)) / per_run(n_samples))
    # the program of polish_size steps takes polish_steps of them (a number it is given)
    size = max(polish_size or 0, polish_steps)

    def polish(u0):
        return sharded_call(lambda u, d, mesh: polish_batch(problem.residuals, u, d, steps=size,
                                                            max_steps=np.int32(polish_steps), mesh=mesh),
                            (u0, batch), mesh, pass_mesh=True)

    # every check's generation and polished fitness, the chunks seen, and the polish that
    # stopped DE (the result, not done twice)
    early = {"checks": [], "chunks": 0}
    stop_rtol = early_stop_tolerance(de.early_stop_rtol, jnp.result_type(float) if dtype is None else dtype)

    def settled(best_u):
        early["chunks"] += 1
        gen, checks = early["chunks"] * de.chunk, early["checks"]
        if checks and gen // de.check_generations == (gen - de.chunk) // de.check_generations:
            return False  # no multiple of check_generations reached: DE goes on without a polish
        pol = polish(best_u)
        fit = fitness_of(pol.cost[:, -1]).reshape(n_data, n_seeds)
        done = agreeing_sets(fit, np.asarray(pol.u).reshape(n_data, n_seeds, dim), stop_rtol)
        before = [f for g, f in checks if g <= gen - de.check_generations]
        if before:
            done |= stalled_sets(fit, before[-1], stop_rtol)
        checks.append((gen, fit))
        if np.all(done):
            early["polish"] = pol
            return True
        return False

    generations = 0
    if start_u is None:
        stops = de.early_stop_rtol > 0 and n_seeds >= EARLY_STOP_MIN_SEEDS and polish_steps > 0
        res = run_de(problem.fitness, batch_keys(key, n_data, n_seeds), batch, dim, de,
                     prepare=problem.prepare, dtype=dtype, progress=progress, desc=desc, mesh=mesh,
                     stop=settled if stops else None)
        u0, fit_de, history, generations = res.best_u, res.best_fitness, res.history, res.generations
    else:
        if polish_steps < 1:
            raise AfrjaxError("a search from given points needs polish steps")
        # host arrays in the search's dtype: the polish's call places them with the batch (a
        # jnp.asarray here put them on one device first, then moved them: 0.5 ms a call)
        start_u = np.asarray(start_u, dtype=jnp.result_type(float) if dtype is None else dtype)
        if start_u.ndim == 3:  # each seed its own start
            if start_u.shape[:2] != (n_data, n_seeds):
                raise AfrjaxError(f"start_u has {start_u.shape[:2]} (data sets, seeds), the search "
                                  f"({n_data}, {n_seeds})")
            u0 = start_u.reshape(n_data * n_seeds, -1)
        else:
            u0 = np.repeat(start_u, n_seeds, axis=0)
        fit_de, history = None, np.zeros((n_data * n_seeds, 0))
    t1 = time.perf_counter()
    if polish_steps > 0:
        pol = early["polish"] if "polish" in early else polish(u0)
        u = pol.u
        fit = fitness_of(pol.cost[:, -1])
        if fit_de is None:  # from given points: the fitness there
            fit_de = finite_or_inf(fitness_of(pol.cost[:, 0]))
    else:
        u, fit = u0, fit_de
    fit = finite_or_inf(np.asarray(fit, dtype=float)).reshape(n_data, n_seeds)
    t2 = time.perf_counter()
    return SearchResult(np.asarray(u).reshape(n_data, n_seeds, dim), fit,
                        np.asarray(fit_de).reshape(n_data, n_seeds), np.argmin(fit, axis=1),
                        np.asarray(history).reshape(n_data, n_seeds, -1),
                        {"de_s": t1 - t0, "polish_s": t2 - t1, "de_generations": generations})
