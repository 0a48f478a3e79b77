"""The plain filterpy peer of ``afrjax estimate``: numpy + filterpy's Kalman filter, nothing else.

    python benchmarks/filterpy_estimate.py LOG.csv PARAMS.json OUT.csv

What a user would write instead of afrjax to estimate every cylinder's A/F from a log with
identified parameters (issue 18): read the event-log CSV and the params JSON with numpy and
json, build the paper's augmented observer (four cylinder states in the cyclic convention and
the sensor's lag state; the ``zoh`` lag with the delay seen at each log's speed and sampling
phase, interpolated between whole events), run ``filterpy.kalman.KalmanFilter`` (``predict``
then ``update``, event by event) and write each event's four cylinder estimates. It is the
same filter as ``afrjax estimate LOG --params P --out E observer.model=augmented
observer.q_step=0`` (one constant speed and sampling phase; the observer's defaults q = 1e-6,
r = 4e-4, an initial covariance of 1 and the first four samples' mean as the initial A/F of
every cylinder), which :mod:`benchmarks.cli` checks it against. Imports numpy and filterpy
only, so its whole-process time is the peer's start-up as well as its work.
"""
from __future__ import annotations

import json
import sys

import numpy as np
from filterpy.kalman import KalmanFilter

N_CYL = 4
Q, R, P0, INIT_SAMPLES = 1e-6, 4e-4, 1.0, 4


def read_log(path):
    """The event log's columns (numpy), the comment lines skipped; ``firing_order`` from its header."""
    order, rows = None, []
    with open(path) as f:
        for line in f:
            if line.startswith("# firing_order:"):
                order = [int(v) for v in line.split(":", 1)[1].strip().split("-")]
            elif not line.startswith("#"):
                rows.append(line)
    return np.genfromtxt(rows, delimiter=",", names=True), order


def augmented_model(c, time_constant_s, delay_events, period_s):
    """``(F, H)`` of the augmented zoh observer: ``y(k) = a y(k-1) + (1 - a) u(k-d-1)``, the
    mixture ``u(k-m) = c . [L(k-m), L(k-m-1), ...]`` on the cyclic state of the last four
    exhausting cylinders, the delay ``d = i + f`` interpolated between whole events."""
    a = np.exp(-period_s / time_constant_s)
    i = int(np.floor(delay_events))
    f = delay_events - i
    folded = np.zeros(N_CYL)
    for j, cj in enumerate(c):
        folded[j % N_CYL] += cj
    s = np.arange(N_CYL)
    row = sum(w * folded[(s + 1 - (i + m)) % N_CYL] for m, w in ((1, (1 - a) * (1 - f)), (2, (1 - a) * f)))
    F = np.zeros((N_CYL + 1, N_CYL + 1))
    F[s, (s - 1) % N_CYL] = 1.0  # the cyclic shift of the paper's eq. 16
    F[N_CYL, :N_CYL] = row
    F[N_CYL, N_CYL] = a
    H = np.zeros((1, N_CYL + 1))
    H[0, N_CYL] = 1.0
    return F, H


def estimate(log, order, params):
    """Each event's four cylinder estimates, shape (n_events, 4) (column = cylinder number - 1)."""
    y = np.asarray(log["afr_sensor"], float)
    period = 120.0 / (float(log["speed_rpm"][0]) * N_CYL)
    delay = params["delay_s"] / period - float(log["sample_phase_deg"][0]) / (720.0 / N_CYL)
    kf = KalmanFilter(dim_x=N_CYL + 1, dim_z=1)
    kf.F, kf.H = augmented_model(params["c"], params["time_constant_s"], delay, period)
    kf.Q = np.diag([Q] * N_CYL + [0.0])
    kf.R = np.array([[R]])
    first = y[np.isfinite(y)][:INIT_SAMPLES]
    kf.x = np.r_[np.full(N_CYL, first.mean()), first[0]][:, None]
    kf.P = P0 * np.eye(N_CYL + 1)
    cyl = np.asarray(log["cylinder"], int) - 1
    pos = {c - 1: p for p, c in enumerate(order)}  # position of each cylinder in the firing order
    est = np.full((len(y), N_CYL), np.nan)
    last = np.full(N_CYL, np.nan)
    for k, yk in enumerate(y):
        kf.predict()
        if np.isfinite(yk):
            kf.update(yk)
        x = kf.x[:N_CYL, 0]
        for j in range(N_CYL):  # state j: the cylinder that exhausted j events ago
            last[order[(pos[cyl[k]] - j) % N_CYL] - 1] = x[j]
        est[k] = last
    return est


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if len(argv) != 3:
        print(__doc__.strip().splitlines()[2].strip(), file=sys.stderr)
        return 2
    log, order = read_log(argv[0])
    with open(argv[1]) as f:
        params = json.load(f)
    est = estimate(log, order, params)
    header = "event," + ",".join(f"afr_est_{i + 1}" for i in range(N_CYL))
    np.savetxt(argv[2], np.column_stack([log["event"], est]), delimiter=",", header=header, comments="",
               fmt=["%d"] + ["%.10g"] * N_CYL)
    return 0


if __name__ == "__main__":
    sys.exit(main())
