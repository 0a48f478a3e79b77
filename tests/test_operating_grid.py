"""Identification over an operating grid (issue 17 items 2, 4, 6): the operating-grid
scenario, one vmapped identification of every grid point into a version-3 map, the model
order chosen by BIC, neighbour smoothing, and the CLI from simulate to the map file."""
import json

import numpy as np
import pytest

from afrjax.cli import main
from afrjax.config import identification_range_deg, load_config
from afrjax.data.eventlog import read_event_log
from afrjax.errors import AfrjaxError
from afrjax.paramsmap import ParamsMap, read_params_or_map
from afrjax.workflows.grid import bic, choose_n_taps, is_grid_log, smooth_grid, split_grid_log
from afrjax.workflows.identify import identify_log
from afrjax.workflows.scenarios import grid_point_config, simulate_log

C_TRUE = [0.6, 0.3, 0.1]  # three taps: the BIC over 2 and 3 taps must pick 3 (4: test_bic_*)
GRID = ["plant=event", "scenario=operating-grid", "scenarios.operating_grid.speeds_rpm=[1200,2800]",
        "scenarios.operating_grid.ivo_base_deg=[200,230]", "scenarios.operating_grid.n_sets=6",
        "scenarios.sensor_step.segment_cycles=20", "sensor.noise_std=0.01", f"mixing.c={C_TRUE}"]
FAST = ["identify.population_size=24", "identify.generations=150", "identify.n_seeds=2",
        "identify.chunk_generations=50", "identify.polish_steps=15", "identify.rls=false"]
IDENT = FAST + ["identify.grid_n_taps=[2,3]", f"mixing.c={C_TRUE}", "plant=event", "identify.grid_delay_profile=true"]


@pytest.fixture(scope="module")
def grid_files(tmp_path_factory):
    d = tmp_path_factory.mktemp("grid")
    log, out = d / "grid.csv", d / "map.json"
    assert main(["simulate", "--out", str(log)] + GRID) == 0
    assert main(["identify", str(log), "--out", str(out), "--no-progress"] + IDENT) == 0
    return log, out


def test_grid_log_says_which_point_each_row_belongs_to(grid_files):
    log = read_event_log(grid_files[0])
    assert is_grid_log(log)
    assert sorted(np.unique(log.grid_point)) == [0, 1, 2, 3]
    g = split_grid_log(log)
    assert g.speed_rpm.tolist() == [1200.0, 2800.0] and g.load.tolist() == [200.0, 230.0]
    for p in g.points:
        assert p.index == p.i * 2 + p.j
        assert np.all(p.steady.speed_rpm == p.speed_rpm) and np.all(p.step.speed_rpm == p.speed_rpm)
        assert len(np.unique(p.steady.set)) == 6
        fuel = p.step.fuel_mg
        assert fuel.max() / fuel.min() == pytest.approx(1.1)  # the step
        # drawn within the point's range (identification_range_deg at that point), which holds
        # load -/+ 15 deg, widened where the valve moves the air less than at 220 deg
        lo, hi = identification_range_deg(grid_point_config(load_config(GRID), p.speed_rpm, p.load, "identification"))
        assert lo <= p.load - 15 and hi >= p.load + 15
        assert np.all(p.steady.ivo_duration_deg >= lo) and np.all(p.steady.ivo_duration_deg <= hi)
        draws = np.unique(p.steady.ivo_duration_deg)  # uniform over it: the mean within 4 sigma
        assert abs(draws.mean() - (lo + hi) / 2) < 4 * (hi - lo) / np.sqrt(12 * draws.size)
    # the sampling phase: one per point, that of the point's speed (as a single-point log there)
    for p in g.points:
        assert np.all(p.steady.phase_deg() == p.step.phase_deg()[0])


def test_map_recovers_the_true_parameters_and_the_number_of_taps(grid_files):
    log = read_event_log(grid_files[0])
    m = read_params_or_map(grid_files[1])
    assert isinstance(m, ParamsMap) and m.shape == (2, 2)
    assert m.extra["model_order"]["n_taps"] == 3
    K_true = np.asarray([float(v) for v in log.meta["K"].split()])
    for row in m.points:
        for p in row:
            np.testing.assert_allclose(p.c, C_TRUE, atol=0.03)
            np.testing.assert_allclose(p.K, K_true, atol=0.01)
            assert p.time_constant_s == pytest.approx(0.05, rel=0.15)
            assert p.delay_s == pytest.approx(0.0375, abs=0.004)
            se = p.extra["std_errors"]
            assert all(x is not None and x > 0 for x in se["c"] + se["K"])
            assert se["delay_s"] is not None and se["time_constant_s"] is not None


def test_map_points_equal_single_point_identification(grid_files):
    """Each point of the map as ``afrjax identify`` gives it on that point's data alone:
    the step with variant sensor-step, then the steady sets with that sensor."""
    cfg = load_config(IDENT + ["identify.progress=false"])
    m = read_params_or_map(grid_files[1])
    g = split_grid_log(read_event_log(grid_files[0]))
    for p in g.points[::3]:  # two of the four points
        sensor = identify_log(p.step, cfg, variant="sensor-step")
        single = identify_log(p.steady, cfg, sensor=sensor)
        got = m.points[p.i][p.j]
        assert got.time_constant_s == pytest.approx(sensor.time_constant_s, rel=1e-4)
        assert got.delay_s == pytest.approx(sensor.delay_s, rel=1e-4)
        np.testing.assert_allclose(got.c, single.c, atol=1e-4)
        # K as identified at the point, before the default smoothing across the grid
        np.testing.assert_allclose(got.extra["unsmoothed"]["K"], single.K, atol=1e-4)
        np.testing.assert_allclose(got.extra["unsmoothed"]["std_errors_K"], single.extra["std_errors"]["K"], rtol=1e-3)
        assert got.extra["fitness"] == pytest.approx(single.extra["fitness"], rel=1e-4)


def test_map_file_is_plain_json_and_malformed_maps_are_refused(grid_files, tmp_path):
    obj = json.loads(grid_files[1].read_text())
    assert obj["format_version"] == 3 and len(obj["map"]["points"]) == 2
    assert obj["map"]["axes"]["speed_rpm"] == [1200.0, 2800.0]
    assert obj["map"]["source"] == str(grid_files[0])  # the log the map comes from
    assert all("sample_phase_deg" in p for row in obj["map"]["points"] for p in row)
    bad = json.loads(grid_files[1].read_text())
    bad["map"]["points"][1] = bad["map"]["points"][1][:1]
    path = tmp_path / "bad.json"
    path.write_text(json.dumps(bad))
    with pytest.raises(AfrjaxError, match=r"^[^\n]*points[^\n]*$"):
        read_params_or_map(path)
    # the map file is not overwritten
    before = grid_files[1].read_text()
    assert main(["identify", str(grid_files[0]), "--out", str(grid_files[1])] + IDENT) == 2
    assert grid_files[1].read_text() == before


def test_smoothing_moves_only_weak_points():
    v = np.array([[1.0, 1.1, 1.2], [1.05, 3.0, 1.25]])
    s = np.full_like(v, 0.01)
    s[1, 1] = 100.0  # a point with (almost) no information
    out, out_s, tau = smooth_grid(v, s)
    # the weak point: the precision-weighted mean of its three neighbours (reference: a loop)
    nb = [(0, 1), (1, 0), (1, 2)]
    w = np.array([1.0 / (s[q] ** 2 + tau ** 2) for q in nb])
    ref = (v[1, 1] / s[1, 1] ** 2 + sum(wi * v[q] for wi, q in zip(w, nb))) / (1 / s[1, 1] ** 2 + w.sum())
    assert out[1, 1] == pytest.approx(ref)
    assert abs(out[1, 1] - np.mean([v[q] for q in nb])) < 0.05
    assert out_s[1, 1] < 1.0
    # precise points whose neighbours differ by much more than their errors move by less than 2 errors
    for q in [(0, 0), (0, 2), (1, 0), (1, 2)]:
        assert abs(out[q] - v[q]) < 2 * s[q]
    # equal values: nothing moves
    flat, _, tau0 = smooth_grid(np.ones_like(v), s)
    np.testing.assert_allclose(flat, 1.0)
    assert tau0 == 0.0


def _synthetic_map(K: np.ndarray, K_se: np.ndarray) -> ParamsMap:
    """A map whose points carry K (n_speed, n_load, n_cyl) with standard errors K_se."""
    from afrjax.paramsfile import IdentifiedParams

    n_s, n_l, _ = K.shape
    rows = tuple(tuple(IdentifiedParams(
        c=np.array([0.5 + 0.002 * i * i, 0.3, 0.15, 0.05 - 0.002 * i * i]), K=K[i, j], time_constant_s=0.05 + 0.001 * j,
        delay_events=2.0, discretisation="zoh", delay_s=0.0375,
        extra={"std_errors": {"K": K_se[i, j].tolist(), "c": [1e-3] * 4, "time_constant_s": 1e-3,
                              "delay_s": 1e-3}}) for j in range(n_l)) for i in range(n_s))
    return ParamsMap(np.linspace(1000.0, 4000.0, n_s), np.linspace(190.0, 240.0, n_l), "ivo_duration_deg", rows, {})


def test_K_smoothing_touches_only_K_and_lowers_its_error_where_K_is_one_value():
    from afrjax.workflows.grid import smooth_map, unsmoothed_map

    rng = np.random.default_rng(0)
    K_true = np.array([0.02, -0.03, 0.04, -0.01])
    se = np.broadcast_to(np.array([[1.0, 3.0, 1.0]] * 5)[..., None], (5, 3, 4)) * 0.002  # one weak column
    raw_err, sm_err = [], []
    for _ in range(200):  # Monte Carlo: the same K everywhere, each point's estimate off by its error
        K = K_true + se * rng.standard_normal(se.shape)
        m = _synthetic_map(K, se)
        sm = smooth_map(m, ("K",))
        Ks = np.array([[p.K for p in row] for row in sm.points])
        raw_err.append((K - K_true) ** 2)
        sm_err.append((Ks - K_true) ** 2)
    raw_rms, sm_rms = np.sqrt(np.mean(raw_err, 0)), np.sqrt(np.mean(sm_err, 0))
    assert np.all(sm_rms[:, 1] < 0.6 * raw_rms[:, 1])  # the weak points gain most
    assert np.all(sm_rms < raw_rms)
    # one map: c, lag and delay untouched; K's errors those of the inverse-variance average
    # (reference: smooth_grid per cylinder); the point keeps its raw K and errors
    K = K_true + se * rng.standard_normal(se.shape)
    m = _synthetic_map(K, se)
    sm = smooth_map(m, ("K",))
    for k in range(4):
        ref, ref_se, _ = smooth_grid(K[..., k], se[..., k])
        for i in range(5):
            for j in range(3):
                p, q = m.points[i][j], sm.points[i][j]
                assert q.K[k] == pytest.approx(ref[i, j]) and q.extra["std_errors"]["K"][k] == pytest.approx(ref_se[i, j])
                assert q.extra["unsmoothed"]["K"][k] == p.K[k]
                assert q.extra["unsmoothed"]["std_errors_K"][k] == p.extra["std_errors"]["K"][k]
                np.testing.assert_array_equal(q.c, p.c)
                assert (q.time_constant_s, q.delay_s) == (p.time_constant_s, p.delay_s)
    assert sm.extra["smoothing"]["parameters"] == ["K"]
    back = unsmoothed_map(sm)  # every point's own values again
    for i in range(5):
        for j in range(3):
            p, q = m.points[i][j], back.points[i][j]
            np.testing.assert_array_equal(q.K, p.K)
            assert q.extra["std_errors"] == p.extra["std_errors"] and "unsmoothed" not in q.extra
            assert q.delay_events == pytest.approx(p.delay_events * 0 + q.delay_s / (120.0 / (4 * m.speed_rpm[i])))
    assert unsmoothed_map(m) is m
    # every parameter with "neighbours"
    allp = smooth_map(m)
    assert not np.array_equal(allp.points[1][1].c, m.points[1][1].c)


def test_pooled_K_is_one_value_over_the_map_and_beats_the_neighbour_average_where_K_is_one():
    """identify.grid_smoothing=pooled: every point gets the precision-weighted mean of the
    map's K (reference: numpy's weighted average and its standard error), the points keep
    their own under "unsmoothed", and the map reports their scatter about it (chi2 per degree
    of freedom, about 1 where they agree within their errors). Monte Carlo over maps with one
    K: a smaller error than the neighbour average at every point."""
    from afrjax.workflows.grid import pool_grid, smooth_map

    rng = np.random.default_rng(1)
    K_true = np.array([0.02, -0.03, 0.04, -0.01])
    se = np.broadcast_to(np.array([[1.0, 3.0, 1.0]] * 5)[..., None], (5, 3, 4)) * 0.002
    K = K_true + se * rng.standard_normal(se.shape)
    m = _synthetic_map(K, se)
    pm = smooth_map(m, ("K",), pooled=True)
    for k in range(4):
        ref = np.average(K[..., k], weights=1.0 / se[..., k] ** 2)
        ref_se = 1.0 / np.sqrt(np.sum(1.0 / se[..., k] ** 2))
        for i in range(5):
            for j in range(3):
                q = pm.points[i][j]
                assert q.K[k] == pytest.approx(ref, rel=1e-12)
                assert q.extra["std_errors"]["K"][k] == pytest.approx(ref_se, rel=1e-12)
                assert q.extra["unsmoothed"]["K"][k] == m.points[i][j].K[k]
                np.testing.assert_array_equal(q.c, m.points[i][j].c)
    assert pm.extra["smoothing"]["method"].startswith("pooled")
    chi2 = pm.extra["smoothing"]["chi2_per_dof"]
    assert set(chi2) == {"K_1", "K_2", "K_3", "K_4"} and all(0.2 < x < 3.0 for x in chi2.values())
    biased = K.copy()
    biased[4, 0] += 10 * se[4, 0]  # one point off by ten of its errors
    assert pool_grid(biased[..., 0], se[..., 0])[2] > 5.0
    raw_err, nb_err, pool_err = [], [], []
    for _ in range(200):
        K = K_true + se * rng.standard_normal(se.shape)
        m = _synthetic_map(K, se)
        nb = np.array([[p.K for p in row] for row in smooth_map(m, ("K",)).points])
        po = np.array([[p.K for p in row] for row in smooth_map(m, ("K",), pooled=True).points])
        nb_err.append((nb - K_true) ** 2)
        pool_err.append((po - K_true) ** 2)
    assert np.all(np.sqrt(np.mean(pool_err, 0)) < np.sqrt(np.mean(nb_err, 0)))


def test_auto_smoothing_pools_K_where_one_K_fits_the_points_and_averages_neighbours_where_not():
    """identify.grid_smoothing=auto (the default): the chi-square of the points about the
    pooled K against its 99 % quantile (Wilson-Hilferty, against scipy's chi2.ppf); maps with
    one K pool it (in about 99 % of Monte Carlo maps), a map whose K moves with speed by ten
    errors keeps the neighbour average, and the map records the test."""
    from scipy.stats import chi2 as chi2_dist

    from afrjax.workflows.grid import chi2_quantile, one_K_fits, smooth_map, smooth_map_as

    for dof in (10, 14, 56, 200):
        assert chi2_quantile(dof) == pytest.approx(chi2_dist.ppf(0.99, dof), rel=0.01)
    rng = np.random.default_rng(2)
    K_true = np.array([0.02, -0.03, 0.04, -0.01])
    se = np.broadcast_to(np.array([[1.0, 3.0, 1.0]] * 5)[..., None], (5, 3, 4)) * 0.002
    fits = [one_K_fits(_synthetic_map(K_true + se * rng.standard_normal(se.shape), se))[0] for _ in range(400)]
    assert 0.97 < np.mean(fits) <= 1.0
    K = K_true + se * rng.standard_normal(se.shape)
    while not one_K_fits(_synthetic_map(K, se))[0]:
        K = K_true + se * rng.standard_normal(se.shape)
    m = _synthetic_map(K, se)
    auto = smooth_map_as(m, "auto")
    assert auto.extra["smoothing"]["auto"]["one_K_fits"] is True
    np.testing.assert_allclose([[p.K for p in row] for row in auto.points],
                               [[p.K for p in row] for row in smooth_map(m, ("K",), pooled=True).points], rtol=0, atol=0)
    trend = K + 10 * se * np.linspace(-1, 1, 5)[:, None, None]  # K that moves with speed
    mt = _synthetic_map(trend, se)
    auto = smooth_map_as(mt, "auto")
    test = auto.extra["smoothing"]["auto"]
    assert test["one_K_fits"] is False and test["chi2"] > test["chi2_99"] and test["dof"] == 14 * 4
    np.testing.assert_allclose([[p.K for p in row] for row in auto.points],
                               [[p.K for p in row] for row in smooth_map(mt, ("K",)).points], rtol=0, atol=0)
    assert smooth_map_as(mt, "none") is mt
    from afrjax.workflows.grid import map_summary  # the CLI's summary says which and why
    assert "one K does not fit every point" in map_summary(auto).splitlines()[0]
    assert "one K fits every point" in map_summary(smooth_map_as(m, "auto")).splitlines()[0]


def test_bic_prefers_the_smaller_model_when_the_fit_is_the_same():
    f, n = np.array([2.0, 2.0]), np.array([1000, 1000])
    best, scores = choose_n_taps({3: (f, n), 4: (f * 0.9999, n)}, 4)
    assert best == 3 and scores[4] > scores[3]
    best, _ = choose_n_taps({3: (f, n), 4: (f * 0.8, n)}, 4)
    assert best == 4
    assert bic(f, n, 0) == pytest.approx(2 * 1000 * np.log(0.02 ** 2))


def test_a_log_without_a_grid_is_not_a_grid(tmp_path):
    out = tmp_path / "x.csv"
    assert main(["simulate", "--out", str(out), "plant=event", "scenarios.identification.n_sets=2"]) == 0
    log = read_event_log(out)
    assert log.grid_point is None and not is_grid_log(log)
    with pytest.raises(AfrjaxError, match="not a grid log"):
        split_grid_log(log)


def test_rotated_taps_fit_steady_sets_exactly_as_well(grid_files):
    """The invariance rotate_taps relies on: in a periodic steady state a delay whole events
    shorter with the taps rotated gives the same readings (4 taps, 4 cylinders)."""
    from afrjax.identify.datasets import steady_data
    from afrjax.identify.objective import ObjectiveSpec, fitness
    from afrjax.plant.event_model import make_params
    from afrjax.workflows.grid import rotate_taps

    p = split_grid_log(read_event_log(grid_files[0])).points[3]
    data, _ = steady_data(p.steady)
    spec = ObjectiveSpec("steady", "zoh", 12)
    period = 120.0 / (p.speed_rpm * 4)
    phase = p.steady.phase_deg()[0] / 180.0  # the delay the samples see: d / period - phase
    c = np.roll([0.6, 0.3, 0.1, 0.0], -1)  # the true taps, wrapped: a delay one event too long
    d = 0.0375 + period
    c2, d2, k = rotate_taps(c, d, period, 4)
    assert k == -1 and np.argmax(c2) == 0 and d2 == pytest.approx(0.0375)
    K = [float(v) for v in read_event_log(grid_files[0]).meta["K"].split()]
    f = [float(fitness(make_params(K, cc, 0.05, dd / period - phase), data, spec)) for cc, dd in ((c, d), (c2, d2))]
    assert f[0] == pytest.approx(f[1], rel=1e-9) and f[0] < 1.5  # noise 0.01 A/F: fitness about 1
    # and it is not a property of any change: the taps alone rotated fit worse
    f_bad = float(fitness(make_params(K, c2, 0.05, d / period - phase), data, spec))
    assert f_bad > 3 * f[0]


def test_several_logs_in_one_call_write_a_map_for_a_grid_log_and_a_point_for_the_others(grid_files, tmp_path,
                                                                                            capsys):
    """``afrjax identify GRID.csv POINT.csv --out DIR``: the grid log gives the same map as
    identified alone, the single-point log a single-point file."""
    point = tmp_path / "point.csv"
    assert main(["simulate", "--out", str(point), "plant=event", "scenarios.identification.n_sets=6",
                 f"mixing.c={C_TRUE}", "seed=3"]) == 0
    out = tmp_path / "params"
    capsys.readouterr()
    assert main(["identify", str(grid_files[0]), str(point), "--out", str(out), "--no-progress"] + IDENT) == 0
    assert "2 of 2 logs identified" in capsys.readouterr().out
    alone, both = read_params_or_map(grid_files[1]), read_params_or_map(out / "grid.json")
    assert isinstance(both, ParamsMap) and both.shape == alone.shape
    for row_a, row_b in zip(alone.points, both.points):
        for a, b in zip(row_a, row_b):
            np.testing.assert_allclose(b.c, a.c, rtol=0, atol=1e-12)
            np.testing.assert_allclose(b.K, a.K, rtol=0, atol=1e-12)
            assert b.delay_s == pytest.approx(a.delay_s, abs=1e-12)
    single = read_params_or_map(out / "point.json")
    assert not isinstance(single, ParamsMap)
    np.testing.assert_allclose(single.c, C_TRUE, atol=0.05)


def test_simulate_summary_counts_steady_sets_and_sensor_steps_apart(grid_files):
    from afrjax.cli.simulate import summary

    line = summary(read_event_log(grid_files[0])).splitlines()[0]
    # GRID: 2 speeds x 2 loads, 6 steady sets and one sensor step per point
    assert "4 grid points (2 speeds x 2 loads), 24 steady sets and 4 sensor steps" in line, line


def test_map_warnings_name_each_point_in_its_load_unit():
    """A point's warning says where it is in the map's own load: degrees of valve duration on
    the EMVT path, milligrams of air charge on the conventional one (it said "deg" for both)."""
    from afrjax.paramsfile import IdentifiedParams
    from afrjax.workflows.grid import map_warnings

    def point(w):
        return IdentifiedParams(np.full(4, 0.25), np.zeros(4), 0.05, 2.0, "zoh", delay_s=0.0375,
                                extra={"warnings": w})

    rows = ((point([]), point(["taps look odd"])), (point(["sensor slow"]), point([])))
    for key, loads, unit in (("ivo_duration_deg", [190.0, 240.0], "deg"), ("air_mg", [246.612, 431.059], "mg")):
        m = ParamsMap(np.array([1000.0, 4000.0]), np.array(loads), key, rows)
        assert map_warnings(m) == [f"grid point 1000 rpm, {loads[1]:g} {unit}: taps look odd",
                                   f"grid point 4000 rpm, {loads[0]:g} {unit}: sensor slow"]

    def failing(w, fit):
        p = point([w, fit] if w else [fit])
        p.extra["fit_check"] = fit
        return p

    # the fit check (a wrong air-flow cubic fails it everywhere) once for the points it
    # fails at, the points' other warnings as before; at one point, as that point's
    one = ParamsMap(np.array([1000.0, 4000.0]), np.array([190.0, 240.0]), "ivo_duration_deg",
                    ((failing("taps look odd", "fits 3.1 times worse"), point([])), (point([]), point([]))))
    assert map_warnings(one) == ["grid point 1000 rpm, 190 deg: taps look odd",
                                 "grid point 1000 rpm, 190 deg: fits 3.1 times worse"]
    three = ParamsMap(np.array([1000.0, 4000.0]), np.array([190.0, 240.0]), "ivo_duration_deg",
                      ((failing("taps look odd", "fits 3.1 times worse"), failing(None, "fits 2.0 times worse")),
                       (point(["sensor slow"]), failing(None, "fits 5.0 times worse"))))
    assert map_warnings(three) == [
        "grid point 1000 rpm, 190 deg: taps look odd", "grid point 4000 rpm, 190 deg: sensor slow",
        "grid points 1000 rpm, 190 deg; 1000 rpm, 240 deg; 4000 rpm, 240 deg (3 of the map's 4), "
        "e.g. 1000 rpm, 190 deg: fits 3.1 times worse"]
    every = ParamsMap(np.array([1000.0, 4000.0]), np.array([190.0, 240.0]), "ivo_duration_deg",
                      tuple(tuple(failing(None, f"fits {k} times worse") for k in (i, j)) for i, j in ((2, 3), (4, 5))))
    assert map_warnings(every) == ["all 4 grid points, e.g. 1000 rpm, 190 deg: fits 2 times worse"]


def test_a_point_whose_sensor_step_went_wrong_takes_its_neighbours_sensor(grid_files, tmp_path):
    """One point's sensor step delayed by 3 events (as if its step came out 75 ms late):
    its own sensor gives implausible taps; its neighbours' median sensor fits its steady
    sets better, is used, and recovers the true taps; the other points are untouched."""
    from dataclasses import replace

    from afrjax.data.eventlog import write_event_log
    from afrjax.identify.identifiability import implausible_taps
    from afrjax.workflows.grid import map_warnings

    log = read_event_log(grid_files[0])
    p0 = split_grid_log(log).points[0]
    rows = np.nonzero(np.asarray(log.grid_point) == p0.index)[0]
    start = rows[0] if p0.step.event[0] == log.event[rows[0]] else rows[-1] - p0.step.n_events + 1
    y = np.asarray(log.afr_sensor).copy()
    seg = y[start:start + p0.step.n_events].copy()
    y[start:start + p0.step.n_events] = np.concatenate([np.full(3, seg[0]), seg[:-3]])
    bad = tmp_path / "bad.csv"
    write_event_log(replace(log, afr_sensor=y), bad)
    out = tmp_path / "map.json"
    assert main(["identify", str(bad), "--out", str(out), "--no-progress"] + IDENT) == 0
    m, clean = read_params_or_map(out), read_params_or_map(grid_files[1])
    fixed = m.points[p0.i][p0.j]
    own = fixed.extra["neighbour_sensor"]
    assert implausible_taps(own["c_own_sensor"]) and own["delay_s_own"] > 0.0375 + 0.05
    assert own["fitness_own_sensor"] > 2 * fixed.extra["fitness"]
    np.testing.assert_allclose(fixed.c, C_TRUE, atol=0.03)
    assert fixed.delay_s == pytest.approx(0.0375, abs=0.004)
    assert any("neighbours' sensor" in w and "is used" in w for w in map_warnings(m))
    assert fixed.extra["sensor"]["source"].startswith("the median of the grid neighbours'")
    assert fixed.extra["sensor"]["fitness"] is None and m.extra["source"] == str(bad)
    for i, row in enumerate(m.points):
        for j, q in enumerate(row):
            if (i, j) != (p0.i, p0.j):
                np.testing.assert_allclose(q.c, clean.points[i][j].c, rtol=0, atol=1e-9)
                assert "neighbour_sensor" not in q.extra


def test_implausible_taps():
    from afrjax.identify.identifiability import implausible_taps

    assert not implausible_taps([0.6, 0.3, 0.1, 0.0]) and not implausible_taps([0.3, 0.4, 0.2, 0.1])
    assert implausible_taps([0.75, 0.0, 0.0, 0.25])      # a gap: the mixture vanishes and comes back
    assert implausible_taps([0.38, 0.28, 0.0, 0.34])
    assert implausible_taps([0.1, 0.2, 0.7])             # the peak third
    assert not implausible_taps([0.59, 0.28, 0.115, 0.013])  # a small last tap is no gap


def test_taps_on_bound_flag_an_active_non_negativity_constraint():
    """A tap at zero means the fit wanted it negative: the grid's neighbour-sensor check
    tries such points too (a refit is kept only where it fits better)."""
    from afrjax.identify.identifiability import implausible_taps, taps_on_bound

    assert taps_on_bound([0.607, 0.315, 0.078, 0.0]) and not implausible_taps([0.607, 0.315, 0.078, 0.0])
    assert taps_on_bound([0.41, 0.246, 0.345, 0.0005])
    assert not taps_on_bound([0.59, 0.28, 0.115, 0.013]) and not taps_on_bound([0.6, 0.3, 0.1])


def test_taps_that_dip_after_their_peak_are_suspect():
    """A stirred junction's taps decay after their peak; a later tap above an earlier one by
    more than TAP_DIP_MARGIN is a sensor error traded into the taps (the charge grid's 2500 rpm /
    240 deg point of 2026-12-21, 4.84 % off with them), so the neighbour-sensor check tries
    such points too. Reference: a plain loop over the pairs after the peak."""
    from afrjax.identify.identifiability import TAP_DIP_MARGIN, suspect_taps, taps_dip

    def dips(c):
        p = int(np.argmax(c))
        return any(c[k] > c[j] + TAP_DIP_MARGIN for j in range(p + 1, len(c)) for k in range(j + 1, len(c)))

    cases = [[0.617, 0.073, 0.195, 0.114], [0.369, 0.284, 0.039, 0.309], [0.429, 0.249, 0.316, 0.007],
             [0.6, 0.3, 0.1, 0.0], [0.3, 0.4, 0.2, 0.1], [0.604, 0.113, 0.146, 0.137], [0.59, 0.28, 0.115, 0.013],
             [0.5, 0.5], [0.4, 0.1, 0.1, 0.4]]
    rng = np.random.default_rng(0)
    cases += [list(rng.dirichlet(np.ones(4))) for _ in range(200)]
    for c in cases:
        assert taps_dip(c) == dips(np.asarray(c)), c
    assert taps_dip([0.617, 0.073, 0.195, 0.114]) and suspect_taps([0.617, 0.073, 0.195, 0.114])
    assert not taps_dip([0.604, 0.113, 0.146, 0.137])  # within the margin: noise, not a dip
    assert not suspect_taps([0.59, 0.28, 0.115, 0.013]) and not suspect_taps([0.3, 0.4, 0.2, 0.1])


PAPER_CUBIC = load_config([]).engine.airflow_coeffs


def _air_range_loop(coeffs, lo, hi, ref):
    """The cubic's (max - min) over [lo, hi] relative to its value at ref, by a plain loop
    over 0.01 deg steps (independent of afrjax.plant.airflow)."""
    a, b, c, d = coeffs
    vals = [((a * x + b) * x + c) * x + d for x in np.arange(lo, hi + 1e-9, 0.01)]
    return (max(vals) - min(vals)) / (((a * ref + b) * ref + c) * ref + d)


def test_widening_reaches_the_air_range_with_the_least_symmetric_widening():
    from afrjax.plant.airflow import airflow_peak_deg, widen_to_air_range

    peak = airflow_peak_deg(PAPER_CUBIC)
    assert 168.0 < peak < 174.0  # the EMVT engine's air-flow peak
    target = _air_range_loop(PAPER_CUBIC, 205.0, 235.0, 220.0)  # the paper's sets at 220 deg
    assert target == pytest.approx(0.344, abs=2e-3)
    # where the sets already span it (240 deg: steep side), nothing changes
    assert widen_to_air_range(PAPER_CUBIC, 225.0, 255.0, 240.0, target, (120.0, 260.0)) == (225.0, 255.0)
    for base in (190.0, 200.0, 215.0):
        lo, hi = widen_to_air_range(PAPER_CUBIC, base - 15, base + 15, base, target, (120.0, 260.0))
        assert lo <= base - 15 and hi >= base + 15
        assert lo >= peak - 1e-9  # never past the turning point: it adds no air range
        assert _air_range_loop(PAPER_CUBIC, lo, hi, base) >= target - 2e-3
        # the least widening: a quarter degree less on the moving sides falls short
        lo2 = lo + 0.25 if lo > peak + 1e-9 else lo
        assert _air_range_loop(PAPER_CUBIC, lo2, hi - 0.25, base) < target
    lo, hi = widen_to_air_range(PAPER_CUBIC, 175.0, 205.0, 190.0, target, (120.0, 260.0))
    assert lo == pytest.approx(peak)  # 190 deg: the short side stops at the peak, the long side goes on
    assert hi - 205.0 > 175.0 - lo + 10.0
    # unreachable: both sides at their stops (the peak and the fit's range)
    assert widen_to_air_range(PAPER_CUBIC, 175.0, 205.0, 190.0, 5.0, (120.0, 250.0)) == (pytest.approx(peak), 250.0)


def test_grid_points_span_the_air_range_of_the_config_point_unless_told_otherwise():
    cfg = load_config(["scenario=operating-grid"])
    target = _air_range_loop(PAPER_CUBIC, *identification_range_deg(cfg), 220.0)
    for load in (190.0, 215.0, 240.0):
        pt = grid_point_config(cfg, 4000.0, load, "identification")
        lo, hi = identification_range_deg(pt)
        assert _air_range_loop(PAPER_CUBIC, lo, hi, load) >= target - 2e-3
        assert lo <= load - 15 and hi >= load + 15
    assert identification_range_deg(grid_point_config(cfg, 4000.0, 240.0, "identification")) == (225.0, 255.0)
    # off: the same span everywhere; absolute bounds and the charge air path are never widened
    off = load_config(["scenario=operating-grid", "scenarios.operating_grid.equal_air_range=false"])
    assert identification_range_deg(grid_point_config(off, 4000.0, 190.0, "identification")) == (175.0, 205.0)
    fixed = load_config(["scenario=operating-grid", "scenarios.identification.ivo_min_deg=200",
                         "scenarios.identification.ivo_max_deg=230"])
    assert identification_range_deg(grid_point_config(fixed, 4000.0, 190.0, "identification")) == (200.0, 230.0)
    charge = load_config(["scenario=operating-grid", "engine.air_path=charge"])
    assert identification_range_deg(grid_point_config(charge, 4000.0, 190.0, "identification")) == (175.0, 205.0)
    # a grid log at 190 deg draws its sets over the widened range
    log = simulate_log(load_config(["plant=event", "scenario=operating-grid", "scenarios.operating_grid.speeds_rpm=[2000]",
                                    "scenarios.operating_grid.ivo_base_deg=[190]", "scenarios.operating_grid.n_sets=40",
                                    "scenarios.operating_grid.sensor_step=false", "scenarios.identification.set_cycles=2"]))
    d = np.asarray(log.ivo_duration_deg)
    assert d.min() < 175.0 and d.max() > 215.0


def test_a_charge_path_grid_log_gives_a_map_over_the_air_charge(tmp_path):
    """The conventional air path (``air_mg``, no valve durations): the grid log keeps its
    charge column, its points split by charge, the map's load is ``air_mg`` (each column at
    its points' mean charge), every point's K is within 3 standard errors of the charge
    path's truth, and ``estimate`` takes a charge-path log with the map."""
    from afrjax.workflows.scenarios import charge_path_K

    over = ["engine.air_path=charge"]
    log_path, map_path = tmp_path / "grid.csv", tmp_path / "map.json"
    assert main(["simulate", "--out", str(log_path)] + GRID + over) == 0
    log = read_event_log(log_path)
    assert log.ivo_duration_deg is None and log.air_mg is not None and log.air_path == "charge"
    g = split_grid_log(log)
    assert g.load_key == "air_mg" and np.all(np.diff(g.load) > 0)
    for j, load in enumerate(g.load):
        column = [np.mean(p.steady.air_mg) for p in g.points if p.j == j]
        assert load == pytest.approx(np.mean(column))
    # an ECU's charge scatters from cycle to cycle (the reference engine's does): within the
    # load-step tolerance a set is still steady, beyond it is not
    from dataclasses import replace

    from afrjax.data.eventlog import CHARGE_STEP_TOLERANCE

    cycle = np.arange(log.n_events) // log.n_cyl
    wobble = 1.0 + 0.25 * CHARGE_STEP_TOLERANCE * np.sin(1.7 * cycle)
    g2 = split_grid_log(replace(log, air_mg=log.air_mg * wobble))
    assert [len(np.unique(p.steady.set)) for p in g2.points] == [len(np.unique(p.steady.set)) for p in g.points]
    from afrjax.workflows.grid import _steady_set

    first = g.points[0].steady
    n = int(np.sum(first.set == first.set[0]))  # the rows of its first set
    half = (n // 2) - (n // 2) % log.n_cyl
    jump = np.where(np.arange(first.n_events) >= half, 1.0 + 3 * CHARGE_STEP_TOLERANCE, 1.0)
    assert _steady_set(first, 0, n) and not _steady_set(replace(first, air_mg=first.air_mg * jump), 0, n)
    assert main(["identify", str(log_path), "--out", str(map_path), "--no-progress"] + IDENT + over) == 0
    m = read_params_or_map(map_path)
    assert isinstance(m, ParamsMap) and m.load_key == "air_mg"
    np.testing.assert_allclose(m.load, g.load)
    truth = charge_path_K(load_config(GRID + over))
    for row in m.points:
        for p in row:
            raw = p.extra["unsmoothed"]
            np.testing.assert_array_less(np.abs(np.asarray(raw["K"]) - truth), 3 * np.asarray(raw["std_errors_K"]))
    steps = tmp_path / "steps.csv"
    assert main(["simulate", "--out", str(steps), "plant=event", "scenario=ivct-steps", "engine.speed_rpm=2000",
                 "engine.ivo_base_deg=215", "sensor.noise_std=0.01", f"mixing.c={C_TRUE}"] + over) == 0
    out = tmp_path / "est.csv"
    assert main(["estimate", str(steps), "--params", str(map_path), "--out", str(out)]) == 0
    assert out.exists()


def test_no_delay_profile_where_the_fuel_is_common(grid_files):
    """EMVT logs (identified with the profile on): every set's fuel is the same for all
    cylinders, so the steady state cannot see the delay's fractional part and the profile is
    not run."""
    m = read_params_or_map(grid_files[1])
    assert all("delay_profile" not in p.extra for row in m.points for p in row)


def test_delay_profile_recovers_a_step_delay_off_by_a_fraction_of_an_event(tmp_path):
    """Charge air path (per-cylinder fuel trims, mixing by mass) on the event plant: each
    point's sensor delay moved 3/8 event late before its steady sets are identified; the
    profile over the sets brings it back to the true 37.5 ms within 1/16 event (its grid is
    1/8), with K within 3 standard errors of the truth; with the step's own (right) delay it
    moves by at most one step of its grid."""
    from afrjax.plant.airflow import event_period_s
    from afrjax.workflows.grid import (_identify_points, _with_delay, identify_grid_sensors,
                                       profile_point_delays)
    from afrjax.workflows.scenarios import charge_path_K

    over = ["engine.air_path=charge"]
    log_path = tmp_path / "grid.csv"
    assert main(["simulate", "--out", str(log_path)] + GRID + over) == 0
    cfg = load_config(IDENT + over + ["identify.progress=false"])
    grid = split_grid_log(read_event_log(log_path))
    pts = grid.points
    sensors = identify_grid_sensors(grid, cfg)
    periods = [float(event_period_s(p.speed_rpm, 4)) for p in pts]
    late = [_with_delay(s, s, 0.0375 + 0.375 * per, per) for s, per in zip(sensors, periods)]
    truth = charge_path_K(load_config(GRID + over))
    for given, far in ((late, True), (sensors, False)):
        params = _identify_points(pts, given, cfg, 3, None, False, {}, "test")
        out = profile_point_delays(params, pts, given, cfg, 3, None, False, {})
        for p, q, per in zip(params, out, periods):
            prof = q.extra["delay_profile"]
            assert len(prof["delay_s"]) == 9 and prof["step_delay_s"] == pytest.approx(p.delay_s)
            if far:
                assert prof["moved"] and prof["evidence"] > 10
                assert q.delay_s == pytest.approx(0.0375, abs=per / 16)
                np.testing.assert_array_less(np.abs(q.K - truth), 3 * np.asarray(q.extra["std_errors"]["K"]))
                assert q.extra["fitness"] < p.extra["fitness"]
            else:
                assert abs(q.delay_s - p.delay_s) <= per / 8 + 1e-9
