"""Parameter maps (issue 17 item 4): the grid type, bilinear interpolation against scipy's
regular-grid interpolator, the version-3 file and its errors."""
import json

import numpy as np
import pytest
from scipy.interpolate import RegularGridInterpolator

from afrjax.errors import AfrjaxError
from afrjax.paramsfile import IdentifiedParams, read_params
from afrjax.paramsmap import (ParamsMap, interpolate, map_from_dict, map_to_dict, read_params_or_map,
                              single_point_map, write_map)

SPEEDS = np.array([1000.0, 1600.0, 2500.0, 4000.0])
LOADS = np.array([190.0, 215.0, 240.0])


def _point(rng, n_taps=4, n_cyl=4):
    c = rng.dirichlet(np.ones(n_taps))
    K = rng.normal(0, 0.03, n_cyl)
    return IdentifiedParams(c=c, K=K - K.mean(), time_constant_s=float(rng.uniform(0.03, 0.08)),
                            delay_events=float("nan"), discretisation="zoh",
                            delay_s=float(rng.uniform(0.02, 0.05)), extra={"fitness": 2.0})


@pytest.fixture(scope="module")
def pmap():
    rng = np.random.default_rng(7)
    pts = tuple(tuple(_point(rng) for _ in LOADS) for _ in SPEEDS)
    return ParamsMap(SPEEDS, LOADS, "ivo_duration_deg", pts)


def test_bilinear_interpolation_equals_scipy_and_clamps_outside(pmap):
    rng = np.random.default_rng(0)
    s = rng.uniform(700, 4500, 200)
    ld = rng.uniform(180, 250, 200)
    got = interpolate(pmap, s, ld)
    grid = pmap.stacked()
    q = np.stack([np.clip(s, SPEEDS[0], SPEEDS[-1]), np.clip(ld, LOADS[0], LOADS[-1])], axis=-1)
    for name in ("c", "K", "time_constant_s", "delay_s"):
        ref = RegularGridInterpolator((SPEEDS, LOADS), getattr(grid, name), method="linear")(q)
        np.testing.assert_allclose(getattr(got.params, name), ref, rtol=0, atol=1e-12, err_msg=name)
    outside = (s < SPEEDS[0]) | (s > SPEEDS[-1]) | (ld < LOADS[0]) | (ld > LOADS[-1])
    assert outside.any() and (~outside).any()
    np.testing.assert_array_equal(got.outside, outside)
    # bilinear weights are convex: the taps still conserve mass, K stays zero-mean
    np.testing.assert_allclose(got.params.c.sum(-1), 1.0, atol=1e-12)
    np.testing.assert_allclose(got.params.K.mean(-1), 0.0, atol=1e-12)


def test_grid_nodes_give_their_own_point(pmap):
    ss, ll = np.meshgrid(SPEEDS, LOADS, indexing="ij")
    got = interpolate(pmap, ss.ravel(), ll.ravel())
    for k, (i, j) in enumerate(np.ndindex(pmap.shape)):
        np.testing.assert_array_equal(got.params.c[k], pmap.points[i][j].c)
        assert got.params.delay_s[k] == pmap.points[i][j].delay_s
    assert not got.outside.any()


def test_single_point_map_is_constant_everywhere():
    p = _point(np.random.default_rng(1))
    m = single_point_map(p, speed_rpm=1600, load=220)
    got = interpolate(m, [800, 1600, 5000], [200, 220, 260])
    np.testing.assert_array_equal(got.params.c, np.tile(p.c, (3, 1)))
    np.testing.assert_array_equal(got.outside, [True, False, True])


def test_file_round_trip_and_old_readers_get_the_central_point(pmap, tmp_path):
    path = write_map(tmp_path / "map.json", pmap)
    back = read_params_or_map(path, n_cyl=4)
    assert isinstance(back, ParamsMap) and back.load_key == "ivo_duration_deg"
    np.testing.assert_array_equal(back.speed_rpm, SPEEDS)
    for name in ("c", "K", "time_constant_s", "delay_s"):
        np.testing.assert_array_equal(getattr(back.stacked(), name), getattr(pmap.stacked(), name))
    obj = json.loads(path.read_text())
    assert obj["format_version"] == 3 and obj["operating_point"]["speed_rpm"] == [1000.0, 4000.0]
    # a reader of single points gets the point nearest the centre: index (1, 1)
    central = read_params(path, n_cyl=4)
    np.testing.assert_array_equal(central.c, pmap.points[1][1].c)
    assert central.delay_s == pmap.points[1][1].delay_s
    with pytest.raises(AfrjaxError, match="exists"):
        write_map(path, pmap)


@pytest.mark.parametrize("mutate, message", [
    (lambda o: o["map"]["axes"].update(speed_rpm=[1000, 900, 2500, 4000]), "strictly increasing"),
    (lambda o: o["map"]["points"].pop(), "must be 4 rows \\(speeds\\) of 3 points"),
    (lambda o: o["map"]["axes"].update(bogus=[1, 2]), "'axes' must be 'speed_rpm' and one load"),
    (lambda o: o["map"]["points"][0][0].pop("delay_s"), "map point \\[0\\]\\[0\\]"),
    (lambda o: o["map"]["points"][1][2].update(c=[0.5, 0.5]), "same number of taps"),
    (lambda o: o["map"].pop("points"), "'map' must hold 'axes' and 'points'"),
])
def test_bad_maps_are_one_line_errors(pmap, mutate, message):
    obj = json.loads(json.dumps(map_to_dict(pmap)))
    mutate(obj)
    with pytest.raises(AfrjaxError, match=message) as exc:
        map_from_dict(obj, n_cyl=4, where="m.json")
    assert "\n" not in str(exc.value) and str(exc.value).startswith("m.json")
