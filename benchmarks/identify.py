"""Speed of identification: afrjax DE (+ polish) against scipy's differential evolution.

Jobs (one run, same process, same data):

- ``de only (40 sets)`` / ``de+polish (40 sets)`` -- the paper's 40 steady sets (default
  scenario, sensor noise 0.02 A/F, sensor known), the 8 parameters K, c; time to accuracy
  ``max |delta c| <= 0.005`` after compilation (``first_call_s`` includes compilation).
  afrjax: the search itself, :func:`afrjax.identify.run_de` (+ :func:`polish_batch`, 20
  Levenberg-Marquardt steps) on prepared data, one seed, population 64, DE/rand/1/bin,
  F 0.7, CR 0.9. The peer: :func:`scipy.optimize.differential_evolution` on the same
  unit-cube parametrisation and data reduction (per-set, per-phase means) with a vectorised
  numpy objective (``vectorized=True``, closed-form steady state through numpy FFTs), the
  same population (64 uniform random members), ``rand1bin``, F 0.7, CR 0.9.
  *DE only*: scipy stopped by a callback the moment the accuracy is reached; afrjax run for
  the fewest generations (steps of 5) that reach it, timed as one compiled scan of them.
  The search is the one :func:`~afrjax.identify.pipeline.identify_data` runs on these data:
  its problem for the data's spec (:func:`~afrjax.identify.objective.data_spec`; before
  2026-12-22 the benchmark took the config's ``mixing.by=mass`` as it stood and timed DE on
  the exact per-set residuals, where the library evaluates the normal form).
  *DE + polish*: both run the fewest DE generations (steps of 5, found on seed 0) after
  which their polish (afrjax: LM, at most 20 steps with its stopping rule; scipy: its own
  ``polish=True``, L-BFGS-B) reaches the accuracy.
  Times: per seed the best of repeated runs (afrjax: repeated until 0.2 s in all; scipy:
  best of 2), then the median over ``repeats`` seeds, for both. afrjax's fitness is the
  same objective in its normal form (:class:`afrjax.identify.objective.SteadyNormalForm`:
  the sets reduced once to a 16 x 16 quadratic form); the scipy peer evaluates the closed
  form per set, as the issue specifies.
  ``identify_data_s`` is the whole :func:`afrjax.identify.identify_data` (with the
  identifiability analysis) at the same settings.
- ``1000 data sets`` -- 1000 independent 40-set data sets (different random durations and
  noise) identified in one vmapped call, sharded over all devices (de+polish settings). The
  peer is sequential afrjax calls, one data set each: a subset is timed and extrapolated
  (``peer_extrapolated_from`` says from how many).

    python -m benchmarks.identify          # full
    python -m benchmarks.identify --quick  # 100 data sets instead of 1000, fewer repeats

``XLA_FLAGS=--xla_force_host_platform_device_count=N`` sets the number of CPU devices for
the sharded batch (default here: 2, the cores of the project machine).
"""
from __future__ import annotations

import os
import sys
import time
from dataclasses import replace

os.environ.setdefault("XLA_FLAGS", "--xla_force_host_platform_device_count=2")

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from afrjax.config import load_config  # noqa: E402
from afrjax.data.eventlog import EventLog  # noqa: E402
from afrjax.workflows.scenarios import event_times_s, make_scenario, simulate_log, true_params  # noqa: E402
from afrjax.identify import (DESettings, batch_keys, batch_mesh, identify_data, pad_batch, polish_batch,  # noqa: E402
                             run_de, shard_batch, sharded_call, stack_data, steady_data, to_params)
from afrjax.identify.objective import data_spec  # noqa: E402
from afrjax.identify.pipeline import problem  # noqa: E402
from afrjax.workflows.identify import settings_from_config, space_from_config  # noqa: E402

from ._util import peak_rss_mb, record, time_call  # noqa: E402
from .scipy_identify import NumpySteadyObjective  # noqa: E402
from afrjax.plant.event_model import simulate  # noqa: E402

ACCURACY = 0.005
DE = ["identify.population_size=64", "identify.strategy=rand1", "identify.differential_weight=0.7",
      "identify.crossover_rate=0.9", "identify.n_seeds=1", "identify.progress=false",
      "identify.chunk_generations=10"]


# --- the scipy peer: the same objective in vectorised numpy --------------------------

# NumpySteadyObjective: benchmarks/scipy_identify.py (also the whole-process peer of `afrjax identify`)


def scipy_de(obj: NumpySteadyObjective, seed: int, *, c_true=None, maxiter: int = 5000,
             polish: bool = False, popsize: int = 64):
    """scipy's DE on ``obj``; with ``c_true`` stopped by a callback at the accuracy.

    **Returns:** ``(seconds, generations, max |delta c|)``.
    """
    from scipy.optimize import differential_evolution

    rng = np.random.default_rng(seed)
    init = rng.uniform(0, 1, (popsize, len(obj.lower)))

    def callback(intermediate_result):
        _, c = obj.params(intermediate_result.x[:, None])
        return bool(np.max(np.abs(c[0] - c_true)) <= ACCURACY)

    t0 = time.perf_counter()
    res = differential_evolution(obj, [(0.0, 1.0)] * len(obj.lower), strategy="rand1bin",
                                 mutation=0.7, recombination=0.9, init=init, polish=polish,
                                 tol=0.0, atol=0.0, maxiter=maxiter, updating="deferred",
                                 vectorized=True, rng=seed,
                                 callback=callback if (c_true is not None and not polish) else None)
    dt = time.perf_counter() - t0
    _, c = obj.params(res.x[:, None])
    return dt, int(res.nit), float(np.max(np.abs(c[0] - c_true))) if c_true is not None else None


# --- data ---------------------------------------------------------------------------

def many_logs(cfg, n: int, seed0: int = 1000) -> list[EventLog]:
    """``n`` independent identification logs (random durations and noise per seed),
    simulated in one vmapped call."""
    scen = [make_scenario(cfg, jax.random.PRNGKey(seed0 + i)) for i in range(n)]
    params = true_params(cfg)
    inputs = jax.tree.map(lambda *xs: np.stack(xs), *[s.inputs() for s in scen])
    sim = jax.jit(jax.vmap(lambda i: simulate(params, i, discretisation=cfg.sensor.discretisation)))
    trace = sim(inputs)
    y = np.asarray(trace.afr_sensor)
    y = y + cfg.sensor.noise_std * np.random.default_rng(seed0).standard_normal(y.shape)
    logs = []
    for i, s in enumerate(scen):
        logs.append(EventLog(event=np.arange(len(s.cylinder)), cylinder=s.cylinder,
                             speed_rpm=s.speed_rpm, ivo_duration_deg=s.ivo_duration_deg,
                             fuel_mg=s.fuel_mg, afr_sensor=y[i], firing_order=(1, 3, 4, 2),
                             set=s.set, time_s=event_times_s(s.speed_rpm, 4),
                             afr_cylinder=np.asarray(trace.afr_cylinder[i])))
    return logs


class AfrjaxSearch:
    """The search itself -- :func:`afrjax.identify.run_de` and, optionally,
    :func:`afrjax.identify.polish_batch` -- on prepared data sets (one seed each)."""

    def __init__(self, cfg, logs, key):
        self.settings = settings_from_config(cfg, logs[0])
        lay, spec = self.settings.layout, self.settings.spec
        space = space_from_config(cfg, lay, logs[0])
        datas = [steady_data(lg, settle_fraction=self.settings.settle_fraction)[0] for lg in logs]
        self.spaces, self.datas = [space] * len(logs), datas
        batch = jax.tree.map(np.asarray, (jax.tree.map(lambda *x: np.stack(x), *self.spaces),
                                          stack_data(datas)))
        keys = np.asarray(batch_keys(key, len(logs), 1))
        # prepared data: padded to the device count and placed on the devices once
        self.mesh = batch_mesh(batch_size=len(logs))
        (keys, self.batch), self.n = pad_batch((keys, batch), self.mesh.devices.size)
        self.keys = shard_batch(keys, self.mesh)
        self._placed = {}
        self.batch = self.placed(self.mesh)
        self.problem = problem(lay, data_spec(spec, datas))
        self.space = space

    def placed(self, mesh):
        """The prepared batch on ``mesh`` (placed once per mesh)."""
        if mesh not in self._placed:
            self._placed[mesh] = shard_batch(jax.tree.map(np.asarray, self.batch), mesh)
        return self._placed[mesh]

    def __call__(self, generations: int, polish_steps: int, keys=None, mesh=None, chunk: int | None = None):
        """The best points after ``generations`` (``chunk``: generations per compiled scan,
        default ``identify.chunk_generations``; each value is a program of its own)."""
        s = self.settings.de
        de_settings = replace(s, generations=generations, chunk_generations=chunk or s.chunk_generations)
        mesh = self.mesh if mesh is None else mesh
        if keys is None and mesh is self.mesh:
            keys = self.keys
        else:
            keys = shard_batch(pad_batch(np.asarray(self.keys if keys is None else keys),
                                         mesh.devices.size)[0], mesh)
        batch = self.placed(mesh)
        de = run_de(self.problem.fitness, keys, batch, self.settings.layout.dim, de_settings,
                    prepare=self.problem.prepare, mesh=mesh,
                    to_host=False)
        u = de.best_u
        if polish_steps:
            u = sharded_call(lambda uu, dd, mesh: polish_batch(self.problem.residuals, uu, dd, steps=polish_steps, mesh=mesh),
                             (u, batch), mesh, pass_mesh=True).u
        return np.asarray(u)[:self.n]  # best points (B, D), unit cube; taps by np_taps


def np_taps(u):
    """Mixing taps of unit-cube points ``u`` (B, D) (stick-breaking; the stick's bounds are [0, 1])."""
    s = np.asarray(u)[:, 4:7]
    rem = np.concatenate([np.ones((len(s), 1)), np.cumprod(1 - s, axis=1)], axis=1)
    return np.concatenate([s, np.ones((len(s), 1))], axis=1) * rem


MIN_TOTAL_S = 0.2  # afrjax's timed calls repeat until they took this long (timeit-style)
PEER_REPEAT = 2  # scipy's runs take 40-150 ms: the best of two


def _scipy_best(run, repeat: int = PEER_REPEAT):
    """The fastest of ``repeat`` scipy runs (``(seconds, generations, max |delta c|)``)."""
    return min((run() for _ in range(repeat)), key=lambda x: x[0])


def _first_accurate(search, c_true, polish_steps: int, keys=None, steps=range(5, 2001, 5)):
    for g in steps:
        if np.max(np.abs(np_taps(search(g, polish_steps, keys))[0] - c_true)) <= ACCURACY:
            return g
    raise RuntimeError("afrjax DE did not reach the accuracy")


def _scipy_first_accurate(obj, c_true, seed, steps=range(5, 2001, 5)):
    for g in steps:
        dt, nit, err = scipy_de(obj, seed, c_true=c_true, maxiter=g, polish=True)
        if err <= ACCURACY:
            return g, dt
    raise RuntimeError("scipy DE + polish did not reach the accuracy")


def run(quick: bool = False) -> list[dict]:
    smoke = quick == "smoke"  # the harness's own check: smallest sizes
    repeats = 1 if smoke else 2 if quick else 3
    n_many = 8 if smoke else 100 if quick else 1000
    cfg0 = load_config([])
    log = simulate_log(cfg0)
    c_true = np.asarray(true_params(cfg0).c)
    key = jax.random.PRNGKey(0)
    cfg = load_config(DE)
    search = AfrjaxSearch(cfg, [log], key)
    records = []
    obj = NumpySteadyObjective(search.datas[0], search.space)
    common = {"data": "40 steady sets x 30 cycles, sensor noise 0.02 A/F, sensor known (8 parameters)",
              "accuracy": f"max |delta c| <= {ACCURACY}", "devices": len(jax.devices()),
              "population": 64, "strategy": "DE/rand/1/bin, F 0.7, CR 0.9"}

    # DE alone: afrjax for the fewest generations (in steps of 5) that reach the accuracy;
    # scipy stopped by its callback at the accuracy (median over seeds)
    t0 = time.perf_counter()
    u0 = search(5, 0)
    first_de = time.perf_counter() - t0
    ref = np.asarray(to_params(search.settings.layout, search.space, jnp.asarray(u0[0])).c)
    assert np.allclose(np_taps(u0)[0], ref, atol=1e-12), "np_taps disagrees with to_params"
    seed_keys = [np.asarray(batch_keys(jax.random.PRNGKey(seed), 1, 1)) for seed in range(repeats)]
    g_seeds = [_first_accurate(search, c_true, 0, k) for k in seed_keys]
    # timed as one compiled scan of all its generations (no progress bar, no early stop:
    # nothing to report between chunks; the search for g above used chunks of 10)
    runs = [time_call(lambda g=g, k=k: search(g, 0, k, chunk=g), repeat=repeats, min_total_s=MIN_TOTAL_S)[1:]
            for g, k in zip(g_seeds, seed_keys)]
    best_de = float(np.median([r[0] for r in runs]))  # median over seeds of the best time
    dc_de = max(float(np.max(np.abs(np_taps(r[1])[0] - c_true))) for r in runs)
    sc = [_scipy_best(lambda seed=seed: scipy_de(obj, seed, c_true=c_true)) for seed in range(repeats)]
    sc_de = float(np.median([x[0] for x in sc]))  # the same for scipy
    records.append(record(
        "de only (40 sets)", best_de, sc_de, first_call_s=first_de, generations_per_seed=g_seeds,
        max_dc=dc_de,
        peer="scipy differential_evolution(vectorized=True, polish=False), callback stop at the accuracy",
        peer_generations=int(np.median([x[1] for x in sc])),
        peer_max_dc=float(np.median([x[2] for x in sc])), peak_mem_mb=peak_rss_mb(), **common))

    # DE + polish: both for the fewest DE generations (steps of 5) whose polish reaches it
    polish_steps = 20
    t0 = time.perf_counter()
    search(5, polish_steps)
    first_p = time.perf_counter() - t0
    g_p = _first_accurate(search, c_true, polish_steps)
    runs_p = [time_call(lambda k=k: search(g_p, polish_steps, k), repeat=repeats,
                        min_total_s=MIN_TOTAL_S)[1:] for k in seed_keys]
    best_p = float(np.median([r[0] for r in runs_p]))  # median over seeds of the best time
    c_p = np.concatenate([r[1] for r in runs_p])
    g_sp, _ = _scipy_first_accurate(obj, c_true, 0)
    sc_runs = [_scipy_best(lambda seed=seed: scipy_de(obj, seed, c_true=c_true, maxiter=g_sp, polish=True))
               for seed in range(repeats)]
    sc_p = float(np.median([x[0] for x in sc_runs]))
    st = search.settings
    st = replace(st, de=replace(st.de, generations=g_p), polish_steps=polish_steps)
    whole = time_call(lambda: identify_data(search.spaces, search.datas, st, key), repeat=1)[1]
    records.append(record(
        "de+polish (40 sets)", best_p, sc_p, first_call_s=first_p, generations=g_p,
        polish_steps=polish_steps, max_dc=float(np.max(np.abs(np_taps(c_p) - c_true))),
        peer_max_dc=max(x[2] for x in sc_runs),
        identify_data_s=whole,
        peer="scipy differential_evolution(vectorized=True, polish=True: L-BFGS-B), fewest "
             "generations (steps of 5) that reach the accuracy", peer_generations=g_sp,
        peak_mem_mb=peak_rss_mb(), **common))

    # many data sets in one call vs sequential afrjax calls (one data set each)
    logs = many_logs(cfg0, n_many)
    many = AfrjaxSearch(cfg, logs, key)
    first_m, best_m, c_m = time_call(lambda: many(g_p, polish_steps), repeat=1)
    errs = np.max(np.abs(np_taps(c_m) - c_true), axis=1)
    one_dev = batch_mesh(jax.devices()[:1])
    one_device_s = time_call(lambda: many(g_p, polish_steps, mesh=one_dev), repeat=1)[1]
    n_seq = 2 if smoke else 10 if quick else 20
    singles = [AfrjaxSearch(cfg, [lg], key) for lg in logs[:n_seq]]
    singles[0](g_p, polish_steps)
    t0 = time.perf_counter()
    for one in singles:
        one(g_p, polish_steps)
    seq_s = (time.perf_counter() - t0) / n_seq * n_many
    records.append(record(
        f"{n_many} data sets, one call", best_m, seq_s, first_call_s=first_m,
        per_data_set_s=best_m / n_many, generations=g_p, polish_steps=polish_steps,
        fraction_within_accuracy=float(np.mean(errs <= ACCURACY)), max_dc_worst=float(errs.max()),
        peer="sequential afrjax calls, one data set each", peer_extrapolated_from=n_seq,
        scipy_extrapolated_s=sc_p * n_many, scipy_ratio=sc_p * n_many / best_m,
        devices=len(jax.devices()), one_device_s=one_device_s, peak_mem_mb=peak_rss_mb()))
    return records


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    records = run(quick="--quick" in argv)
    cols = ("job", "afrjax_s", "peer_s", "ratio", "first_call_s", "peak_mem_mb")
    print(" | ".join(f"{c:>22}" for c in cols))
    for r in records:
        print(" | ".join(f"{r[c]:>22.4g}" if isinstance(r.get(c), float) else f"{str(r.get(c)):>22}"
                         for c in cols))
    for r in records:
        extra = {k: v for k, v in r.items() if k not in cols}
        print(f"{r['job']}: {extra}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
