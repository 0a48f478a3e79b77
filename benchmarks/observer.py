"""Speed of the Kalman observer against filterpy's loop and a plain numpy loop.

The augmented ``zoh`` observer (5 states) of the paper's engine, float64 everywhere, sensor
readings of the event model in periodic steady state plus 0.02 A/F noise, no gating.

Jobs (``--quick``: smaller):
- one log of 10,000 events: the full filter (:func:`afrjax.observer.kalman_filter`,
  means, variances, innovations) and the steady-state-gain filter;
- 1024 logs x 10,000 events: :func:`afrjax.observer.kalman_filter_batch` with a
  covariance per log (the general case: NaN patterns and gates of their own), the same
  with one shared sampling mask (exact; the covariance recursion runs once), and the
  steady-state-gain filter; the batch jobs return the filtered means, shape
  (n_logs, n_events, n_state), and the last two once more in the filter's own layout
  (n_events, n_state, n_logs), which saves the final transpose (a third of the time).

Peers, in the same process on the same data, run on a subset of the events (filterpy would
take far too long on 10 million): ``filterpy.kalman.KalmanFilter`` (``predict``/``update``
per event, one log), and a plain numpy loop over events (one log; for the batch jobs the
loop is vectorised over the logs). ``peer_s`` is the filterpy time per event times the
job's events (extrapolated, ``peer_events`` says how many were timed), ``ratio`` =
``peer_s / afrjax_s``; ``numpy_s`` and ``ratio_numpy`` likewise. ``afrjax_s`` is the best of
``repeats`` after compilation, repeated until the calls took :data:`MIN_TOTAL_S` in all (as
``timeit``'s autorange and the identify benchmark: a one-log filter of 2-3 ms timed three
times read 2.3 or 3.2 ms on the same code); the peers' times are the best of
:data:`PEER_REPEAT` runs; ``first_call_s`` includes compilation. The floor:
``flops_per_event`` (counted for the algorithm as written) over this machine's measured
matrix-multiply rate, and output bytes per event over its measured copy bandwidth;
``floor_events_per_s`` is the lower of the two bounds.

    python -m benchmarks.observer          # full sizes
    python -m benchmarks.observer --quick
"""
from __future__ import annotations

import math
import os
import sys
import time

os.environ.setdefault("XLA_FLAGS", "--xla_force_host_platform_device_count=1")

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
from filterpy.kalman import KalmanFilter  # noqa: E402

from afrjax.observer import (FilterInit, initial_state, kalman_filter, kalman_filter_batch,  # noqa: E402
                             make_observer_model, steady_state_filter, steady_state_gains)
from afrjax.plant.airflow import event_period_s  # noqa: E402
from afrjax.plant.event_model import EventInputs, make_params, periodic_steady_state  # noqa: E402

from ._util import peak_rss_mb, record, time_call  # noqa: E402

FO = (1, 3, 4, 2)
N_STATE = 5
#: flops per event as written (n = 5): predict m 2n^2, P 4n^3 + n^2; innovation 2n^2 + 4n;
#: gain and mean 3n; Joseph 2n^2 + 2n^2 + 2n^2 + n; symmetrise 2n^2
FLOPS_FULL = 2 * 25 + 4 * 125 + 25 + 2 * 25 + 20 + 15 + 6 * 25 + 5 + 2 * 25
#: steady-state gains: F m 2n^2, H m 2n, K v 2n
FLOPS_STEADY = 2 * 25 + 2 * 5 + 2 * 5


def _model():
    params = make_params([0.02, -0.03, 0.04, -0.01], [0.516, 0.278, 0.132, 0.074], 0.05, 2.0)
    return make_observer_model(params, event_period_s(1600.0, 4), FO, q=1e-6, r=4e-4)


def _readings(n_logs: int, n_events: int, seed: int = 0) -> np.ndarray:
    cyl = np.asarray(FO) - 1
    ivo = np.asarray([210.0, 232.0, 228.0, 214.0])[cyl]
    ss = periodic_steady_state(make_params([0.02, -0.03, 0.04, -0.01], [0.516, 0.278, 0.132, 0.074],
                                           0.05, 2.0),
                               EventInputs(jnp.asarray(cyl), jnp.asarray(ivo), jnp.full(4, 23.96),
                                           jnp.full(4, 1600.0)))
    rng = np.random.default_rng(seed)
    return np.tile(np.asarray(ss.afr_sensor), (n_logs, n_events // 4)) + 0.02 * rng.standard_normal((n_logs, n_events))


# --- Peers ---------------------------------------------------------------------------------

def filterpy_loop(model, y, m0, P0):
    kf = KalmanFilter(dim_x=N_STATE, dim_z=1)
    kf.F, kf.H = np.asarray(model.F[0]), np.asarray(model.H[0])[None, :]
    kf.Q, kf.R = np.asarray(model.Q), np.array([[float(model.R)]])
    kf.x, kf.P = np.asarray(m0)[:, None].copy(), np.asarray(P0).copy()
    out = np.empty((len(y), N_STATE))
    for k, yk in enumerate(y):
        kf.predict()
        kf.update(yk)
        out[k] = kf.x[:, 0]
    return out


def numpy_loop(model, Y, m0, P0):
    """Kalman loop over events in numpy, vectorised over the logs: Y (n_logs, n_events)."""
    F, H, Q, R = np.asarray(model.F[0]), np.asarray(model.H[0]), np.asarray(model.Q), float(model.R)
    m = np.array(np.broadcast_to(m0, (Y.shape[0], N_STATE)))
    P = np.array(np.broadcast_to(P0, (Y.shape[0], N_STATE, N_STATE)))
    I = np.eye(N_STATE)
    out = np.empty(Y.shape + (N_STATE,))
    for k in range(Y.shape[1]):
        m = m @ F.T
        P = F @ P @ F.T + Q
        PHt = P @ H
        S = PHt @ H + R
        K = PHt / S[:, None]
        m = m + K * (Y[:, k] - m @ H)[:, None]
        IKH = I - K[:, :, None] * H[None, None, :]
        P = IKH @ P @ np.swapaxes(IKH, 1, 2) + R * K[:, :, None] * K[:, None, :]
        P = 0.5 * (P + np.swapaxes(P, 1, 2))
        out[:, k] = m
    return out


# --- Machine ------------------------------------------------------------------------------

def machine_rates():
    """Measured float64 matrix-multiply rate [flop/s] and copy bandwidth [byte/s]."""
    a = np.random.default_rng(0).standard_normal((768, 768))
    a @ a
    best = math.inf
    for _ in range(5):
        t0 = time.perf_counter()
        a @ a
        best = min(best, time.perf_counter() - t0)
    flops = 2 * 768 ** 3 / best
    x = np.ones(2 ** 25)  # 256 MiB
    y = np.empty_like(x)
    np.copyto(y, x)
    best = math.inf
    for _ in range(3):
        t0 = time.perf_counter()
        np.copyto(y, x)
        best = min(best, time.perf_counter() - t0)
    return flops, 2 * x.nbytes / best  # read + write


# --- Jobs ---------------------------------------------------------------------------------

MIN_TOTAL_S = 0.2  # afrjax's timed calls repeat until they took this long (and at least `repeats` times)
PEER_REPEAT = 3  # the peers' loops: the best of this many runs (one in the smoke run)


def _time(fn, args, repeats):
    t0 = time.perf_counter()
    compiled = jax.jit(fn).lower(*args).compile()
    out = jax.block_until_ready(compiled(*args))
    first = time.perf_counter() - t0
    _, best, out = time_call(compiled, *args, repeat=repeats, min_total_s=MIN_TOTAL_S if repeats > 1 else 0.0)
    mem = compiled.memory_analysis()
    mb = ((mem.temp_size_in_bytes + mem.argument_size_in_bytes + mem.output_size_in_bytes) / 2 ** 20
          if mem is not None else math.nan)
    return out, best, first, mb


def _best_of(fn, repeat: int):
    """``(seconds, result)``: the fastest of ``repeat`` runs of ``fn()``."""
    best, out = math.inf, None
    for _ in range(repeat):
        t0 = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t0)
    return best, out


def _peer_rates(model, Y, m0, P0, n_peer: int, batched: bool, repeat: int = PEER_REPEAT):
    """Seconds per event of filterpy (one log) and numpy (one log, or vectorised over Y's
    logs), on the first ``n_peer`` events, the best of ``repeat`` runs each; plus their
    outputs (for the agreement with afrjax)."""
    y1 = Y[0, :n_peer]
    fp_t, fp = _best_of(lambda: filterpy_loop(model, y1, m0[0], P0[0]), repeat)
    Yn = Y[:, :n_peer] if batched else Y[:1, :n_peer]
    np_t, npo = _best_of(lambda: numpy_loop(model, Yn, m0[: Yn.shape[0]], P0[0]), repeat)
    return fp_t / n_peer, np_t / Yn.size, fp, npo


def _record(job, n_events_total, afrjax_s, first, mb, fp_s, np_s, n_peer, flops, out_bytes,
            rates, agree):
    flop_rate, bandwidth = rates
    floor = min(flop_rate / flops, bandwidth / out_bytes)
    peer_s, numpy_s = fp_s * n_events_total, np_s * n_events_total
    return record(job, afrjax_s, peer_s, numpy_s=numpy_s, ratio_numpy=numpy_s / afrjax_s,
                  first_call_s=first, peak_mem_mb=mb, events=n_events_total,
                  events_per_s=n_events_total / afrjax_s, filterpy_events_per_s=1 / fp_s,
                  numpy_events_per_s=1 / np_s, peer_events=n_peer, peer_extrapolated=True,
                  flops_per_event=flops, output_bytes_per_event=out_bytes,
                  machine_gflops=flop_rate / 1e9, machine_gb_s=bandwidth / 1e9,
                  floor_events_per_s=floor, fraction_of_floor=n_events_total / afrjax_s / floor,
                  max_abs_diff_vs_peers=agree)


def run(quick: bool = False) -> list[dict]:
    n_single, n_logs, n_batch, n_peer = ((400, 8, 200, 100) if quick == "smoke" else (2000, 64, 1000, 500) if quick
                                         else (10_000, 1024, 10_000, 2000))
    repeats = 1 if quick == "smoke" else 3
    model = _model()
    rates = machine_rates()
    Y = _readings(n_logs, max(n_single, n_batch))
    Yj = jnp.asarray(Y)
    inits = jax.vmap(lambda y: initial_state(model, y, 4))(Yj)
    m0, P0 = np.asarray(inits.mean), np.asarray(inits.cov)
    records = []

    # one log
    y1 = Yj[0, :n_single]
    ph1 = jnp.zeros(n_single, jnp.int32)
    init1 = FilterInit(inits.mean[0], inits.cov[0])
    peer_repeat = 1 if quick == "smoke" else PEER_REPEAT
    fp_s, np_s, fp, npo = _peer_rates(model, Y, m0, P0, n_peer, batched=False, repeat=peer_repeat)
    (res, t, first, mb) = _time(lambda y, i: kalman_filter(model, y, ph1, i, cov="diag"), (y1, init1), repeats)
    agree = float(max(np.abs(np.asarray(res.mean[:n_peer]) - fp).max(),
                      np.abs(np.asarray(res.mean[:n_peer]) - npo[0]).max()))
    records.append(_record(f"1 log x {n_single} events, full filter", n_single, t, first, mb,
                           fp_s, np_s, n_peer, FLOPS_FULL, 8 * (2 * N_STATE + 2) + 1, rates, agree))
    cycle = jnp.zeros(1, jnp.int32)
    (res_ss, t, first, mb) = _time(lambda y, m: steady_state_filter(
        model, steady_state_gains(model, cycle), y, ph1, m), (y1, init1.mean), repeats)
    agree = float(np.abs(np.asarray(res_ss.mean[-1]) - np.asarray(res.mean[-1])).max())
    records.append(_record(f"1 log x {n_single} events, steady-state gains", n_single, t, first, mb,
                           fp_s, np_s, n_peer, FLOPS_STEADY, 8 * (N_STATE + 2) + 1, rates, agree))

    # a batch of logs
    Yb = Yj[:, :n_batch]
    phb = jnp.zeros(n_batch, jnp.int32)
    total = n_logs * n_batch
    fp_s, np_s, _, npo = _peer_rates(model, Y, m0, P0, n_peer, batched=True, repeat=peer_repeat)
    (mean_b, t, first, mb) = _time(lambda y, i: kalman_filter_batch(model, y, phb, i).mean, (Yb, inits), repeats)
    agree = float(np.abs(np.asarray(mean_b[:, :n_peer]) - npo).max())
    records.append(_record(f"{n_logs} logs x {n_batch} events, full filter (covariance per log)",
                           total, t, first, mb, fp_s, np_s, n_peer, FLOPS_FULL, 8 * N_STATE, rates, agree))
    shared = FilterInit(inits.mean, inits.cov[0])
    mask = jnp.ones(n_batch, bool)
    (mean_s, t, first, mb) = _time(lambda y, i: kalman_filter_batch(model, y, phb, i, mask=mask).mean,
                                   (Yb, shared), repeats)
    agree = float(np.abs(np.asarray(mean_s) - np.asarray(mean_b)).max())
    records.append(_record(f"{n_logs} logs x {n_batch} events, full filter (shared sampling mask)",
                           total, t, first, mb, fp_s, np_s, n_peer,
                           FLOPS_STEADY + FLOPS_FULL / n_logs, 8 * N_STATE, rates, agree))
    steady = lambda y, m: steady_state_filter(model, steady_state_gains(model, cycle), y, phb, m).mean
    (mean_ss, t, first, mb) = _time(steady, (Yb, inits.mean), repeats)
    agree = float(np.abs(np.asarray(mean_ss[:, -1]) - np.asarray(mean_b[:, -1])).max())
    records.append(_record(f"{n_logs} logs x {n_batch} events, steady-state gains", total, t, first,
                           mb, fp_s, np_s, n_peer, FLOPS_STEADY, 8 * N_STATE, rates, agree))
    # the same two with the means kept in the filter's own layout (n_events, n_state, n_logs):
    # moving the log axis back cancels the transpose to (n_logs, n_events, n_state)
    events_major = lambda f: (lambda y, i: jnp.moveaxis(f(y, i), 0, -1))
    for name, fn, arg, ref, flops in [
            ("full filter (shared sampling mask)",
             lambda y, i: kalman_filter_batch(model, y, phb, i, mask=mask).mean, shared, mean_s,
             FLOPS_STEADY + FLOPS_FULL / n_logs),
            ("steady-state gains", steady, inits.mean, mean_ss, FLOPS_STEADY)]:
        (out, t, first, mb) = _time(events_major(fn), (Yb, arg), repeats)
        agree = float(np.abs(np.moveaxis(np.asarray(out), -1, 0) - np.asarray(ref)).max())
        records.append(_record(f"{n_logs} logs x {n_batch} events, {name}, means (events, state, logs)",
                               total, t, first, mb, fp_s, np_s, n_peer, flops, 8 * N_STATE, rates, agree))
    records.append(multirate_record(model, Y, m0, n_single, n_peer, repeats))
    peak = peak_rss_mb()
    for r in records:
        r["process_peak_rss_mb"] = peak
    return records


def multirate_record(model, Y, m0, n_events: int, n_peer: int, repeats: int, m: int = 4) -> dict:
    """Four readings per event (phases 0, 45, 90, 135 deg CA) on one log: the multi-rate
    observer (:mod:`afrjax.observer.multirate`, sequential scalar updates) against filterpy
    with the event's readings as one measurement vector, on the same readings."""
    from afrjax.observer.multirate import last_reading_means, make_multirate_model

    params = make_params([0.02, -0.03, 0.04, -0.01], [0.516, 0.278, 0.132, 0.074], 0.05, 2.0)
    mr = make_multirate_model(params, event_period_s(1600.0, 4), FO, 2.0 - np.arange(m) * 0.25, r=4e-4)
    n = 4 + m
    rng = np.random.default_rng(1)
    y = np.repeat(Y[0, :n_events, None], m, axis=1) + 0.02 * rng.standard_normal((n_events, m))
    q_diag = np.r_[np.full(4, 1e-6), np.zeros(m)]
    q_steps = np.zeros((n_events, m, n))
    q_steps[:, 0] = q_diag
    mean0 = np.r_[np.asarray(m0[0])[:4], np.full(m, float(m0[0][4]))]
    init = FilterInit(jnp.asarray(mean0), jnp.eye(n))
    yf, ph, qf = jnp.asarray(y.reshape(-1)), jnp.tile(jnp.arange(m, dtype=jnp.int32), n_events), jnp.asarray(
        q_steps.reshape(-1, n))
    (res, t, first, mb) = _time(lambda y, i: kalman_filter(mr, y, ph, i, q_event=qf, cov="diag"), (yf, init), repeats)

    def filterpy_vector_loop():
        kf = KalmanFilter(dim_x=n, dim_z=m)
        kf.F, kf.H, kf.Q, kf.R = np.asarray(mr.F[0]), np.asarray(mr.H), np.diag(q_diag), 4e-4 * np.eye(m)
        kf.x, kf.P = mean0[:, None].copy(), np.eye(n)
        out = np.empty((n_peer, n))
        for k in range(n_peer):
            kf.predict()
            kf.update(y[k][:, None])
            out[k] = kf.x[:, 0]
        return out

    fp_t, out = _best_of(filterpy_vector_loop, PEER_REPEAT if repeats > 1 else 1)
    fp_s = fp_t / n_peer
    agree = float(np.abs(np.asarray(last_reading_means(res.mean, m))[:n_peer] - out).max())
    return record(f"1 log x {n_events} events x {m} readings, multi-rate filter", t, fp_s * n_events,
                  first_call_s=first, peak_mem_mb=mb, events=n_events, readings_per_event=m,
                  events_per_s=n_events / t, filterpy_events_per_s=1 / fp_s, peer_events=n_peer,
                  peer_extrapolated=True, max_abs_diff_vs_peers=agree)


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    records = run(quick="--quick" in argv)
    print(f"{'job':<90} {'afrjax_s':>9} {'ev/s':>9} {'fp ratio':>9} {'np ratio':>9} {'floor ev/s':>10} "
          f"{'of floor':>8} {'first_s':>7}")
    for r in records:
        print(f"{r['job']:<90} {r['afrjax_s']:9.4f} {r['events_per_s']:9.3g} {r['ratio']:9.0f} "
              f"{r['ratio_numpy']:9.1f} {r['floor_events_per_s']:10.3g} {r['fraction_of_floor']:8.3f} "
              f"{r['first_call_s']:7.2f}")
    r0 = records[0]
    print(f"peers per event: filterpy {1e6 / r0['filterpy_events_per_s']:.1f} us (timed on "
          f"{r0['peer_events']} events, one log), numpy {1e6 / r0['numpy_events_per_s']:.1f} us (one log), "
          f"numpy vectorised over the batch {1e9 / records[2]['numpy_events_per_s']:.0f} ns; machine "
          f"{r0['machine_gflops']:.1f} GFLOP/s (768^2 matmul), {r0['machine_gb_s']:.1f} GB/s (copy)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
