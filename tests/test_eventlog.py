"""Event-log CSV: round trip, and a one-line error for every malformed file."""
import warnings

import numpy as np
import pytest

from afrjax.data.eventlog import EventLog, event_log_to_csv, read_event_log, write_event_log
from afrjax.errors import AfrjaxError, AfrjaxWarning

HEADER = "event,cylinder,speed_rpm,ivo_duration_deg,fuel_mg,afr_sensor"


def rows(n=8, fo=(1, 3, 4, 2)):
    return [f"{k},{fo[k % 4]},1600,220,24,14.6" for k in range(n)]


def write(tmp_path, lines, name="log.csv"):
    p = tmp_path / name
    p.write_text("\n".join(lines) + "\n")
    return p


def small_log():
    n = 8
    return EventLog(event=np.arange(n), cylinder=np.tile([1, 3, 4, 2], 2), speed_rpm=np.full(n, 1600.0),
                    ivo_duration_deg=np.linspace(210, 230, n), fuel_mg=np.full(n, 23.96),
                    afr_sensor=np.r_[14.5, np.nan, np.linspace(14, 15, 6)], firing_order=(1, 3, 4, 2),
                    set=np.repeat([0, 1], 4), time_s=np.arange(n) * 0.01875,
                    afr_cylinder=np.linspace(13, 16, n), meta={"plant": "event"})


def test_round_trip_is_exact(tmp_path):
    log = small_log()
    p = write_event_log(log, tmp_path / "a.csv")
    back = read_event_log(p)
    for f in ("event", "cylinder", "speed_rpm", "ivo_duration_deg", "fuel_mg", "afr_sensor", "set",
              "time_s", "afr_cylinder"):
        np.testing.assert_array_equal(getattr(back, f), getattr(log, f))
    assert back.firing_order == (1, 3, 4, 2)
    assert back.meta["plant"] == "event"
    assert back.inputs().cylinder.tolist() == [0, 2, 3, 1] * 2


def test_write_refuses_to_overwrite(tmp_path):
    p = tmp_path / "a.csv"
    p.write_text("precious")
    with pytest.raises(AfrjaxError, match="exists; pass --force"):
        write_event_log(small_log(), p)
    assert p.read_text() == "precious"
    write_event_log(small_log(), p, force=True)
    assert read_event_log(p).n_events == 8


def test_firing_order_inferred_from_first_cycle_and_comment(tmp_path):
    log = read_event_log(write(tmp_path, [HEADER, *rows(8, (1, 2, 4, 3))]))
    assert log.firing_order == (1, 2, 4, 3)
    # a log may start at any cylinder of the order given in the comment
    lines = ["# firing_order: 1-3-4-2", HEADER] + [f"{k},{(3, 4, 2, 1)[k % 4]},1600,220,24,14.6" for k in range(8)]
    assert read_event_log(write(tmp_path, lines, "b.csv")).firing_order == (1, 3, 4, 2)


MALFORMED = {
    "missing column": ([HEADER.replace(",fuel_mg", ""), *[r.rsplit(",", 2)[0] + ",14.6" for r in rows()]],
                       r"line 1: missing column 'fuel_mg'"),
    "non-numeric cell": ([HEADER, *rows(3), "3,2,1600,abc,24,14.6"], r"line 5, column 'ivo_duration_deg': 'abc' is not a number"),
    "non-consecutive events": ([HEADER, *rows(3), "4,2,1600,220,24,14.6"], r"line 5, column 'event': .*expected 3, got 4"),
    "broken firing order": (["# firing_order: 1-3-4-2", HEADER, *rows(4), "4,3,1600,220,24,14.6"],
                            r"line 7, column 'cylinder': cylinder 3 breaks the firing order 1-3-4-2 \(expected 1\)"),
    "cylinder out of range": (["# firing_order: 1-3-4-2", HEADER, *rows(2), "2,7,1600,220,24,14.6"], r"line 5, column 'cylinder': cylinder 7"),
    "NaN in an input": ([HEADER, *rows(2), "2,4,1600,220,nan,14.6"], r"line 4, column 'fuel_mg': NaN in an input column"),
    "empty input cell": ([HEADER, *rows(2), "2,4,,220,24,14.6"], r"line 4, column 'speed_rpm': '' is not a number"),
    "non-positive speed": ([HEADER, *rows(4), "4,1,0,220,24,14.6"], r"line 6, column 'speed_rpm': must be positive"),
    "non-positive fuel": ([HEADER, *rows(4), "4,1,1600,220,-1,14.6"], r"line 6, column 'fuel_mg': must be positive"),
    "duration out of range": ([HEADER, *rows(5), "5,3,1600,300,24,14.6"], r"line 7, column 'ivo_duration_deg': 300 deg CA lies outside"),
    "header only": ([HEADER], r"no data rows"),
    "infinite input": ([HEADER, *rows(2), "2,4,1600,inf,24,14.6"], r"line 4, column 'ivo_duration_deg': infinite value"),
    "infinite sensor": ([HEADER, *rows(2), "2,4,1600,220,24,-inf"], r"line 4, column 'afr_sensor': infinite value"),
    "wrong cell count": ([HEADER, *rows(2), "2,4,1600,220,24"], r"line 4: expected 6 cells, got 5"),
    "non-integer event": ([HEADER, *rows(1), "1.5,3,1600,220,24,14.6"], r"line 3, column 'event': '1.5' is not an integer"),
    "duplicate column": ([HEADER + ",fuel_mg", *[r + ",1" for r in rows()]], r"column 'fuel_mg' appears twice"),
    "sets not contiguous": ([HEADER + ",set", *[r + f",{s}" for r, s in zip(rows(), [0, 0, 1, 1, 0, 0, 2, 2])]],
                            r"line 6, column 'set': rows of set 0 are not contiguous"),
    "first cycle not a permutation": ([HEADER, *[f"{k},{c},1600,220,24,14.6" for k, c in enumerate([1, 3, 3, 2])]],
                                      r"cannot infer the firing order from the first cycle \[1, 3, 3\]"),
}


@pytest.mark.parametrize("case", sorted(MALFORMED))
def test_malformed_file_gives_one_line_error(tmp_path, case):
    lines, pattern = MALFORMED[case]
    p = write(tmp_path, lines)
    with pytest.raises(AfrjaxError, match=pattern) as info:
        read_event_log(p)
    msg = str(info.value)
    assert "\n" not in msg and str(p) in msg


def test_empty_and_binary_and_missing_files(tmp_path):
    empty = tmp_path / "empty.csv"
    empty.write_text("")
    with pytest.raises(AfrjaxError, match="empty file"):
        read_event_log(empty)
    binary = tmp_path / "bin.csv"
    binary.write_bytes(b"\x89PNG\xff\xfe\x00\x01")
    with pytest.raises(AfrjaxError, match="not a text"):
        read_event_log(binary)
    with pytest.raises(AfrjaxError, match="no such file"):
        read_event_log(tmp_path / "nope.csv")


def test_missing_and_out_of_range_sensor_samples(tmp_path):
    lines = [HEADER, "0,1,1600,220,24,14.6", "1,3,1600,220,24,", "2,4,1600,220,24,nan",
             "3,2,1600,220,24,3.0", "4,1,1600,220,24,45", "5,3,1600,220,24,14.7"]
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        log = read_event_log(write(tmp_path, lines))
    ours = [w for w in caught if issubclass(w.category, AfrjaxWarning)]
    assert len(ours) == 1 and "2 afr_sensor reading(s) outside [5, 30]" in str(ours[0].message)
    assert np.isnan(log.afr_sensor[1:5]).all()
    assert log.afr_sensor[0] == 14.6 and log.afr_sensor[5] == 14.7


def test_csv_text_has_metadata_and_canonical_columns():
    text = event_log_to_csv(small_log(), meta={"seed": "3"})
    lines = text.splitlines()
    assert lines[0].startswith("# ") and "# seed: 3" in lines and "# firing_order: 1-3-4-2" in lines
    header = next(l for l in lines if not l.startswith("#"))
    assert header.split(",")[:2] == ["event", "cylinder"] and header.endswith("afr_cylinder")


def test_cells_read_as_python_reads_them(tmp_path):
    """The columns are converted in one numpy call: the values must be float(cell) for every
    spelling a CSV may hold (exponents, signs, spaces, integers written as floats), with an
    empty or NaN sensor cell as NaN."""
    import csv

    fuel = ["24", "2.4e1", "+23.96", " 23.960000000000001 ", "23.95999999999999996", "0.024E3", "24.", "2_4"]
    sensor = ["14.6", "", "nan", "1.46e1", " 14.700000000000001", "-0.0", "15", "14.6"]
    lines = [HEADER] + [f"{k}.0,{(1, 3, 4, 2)[k % 4]},1600,220,{f},{y}" for k, (f, y) in enumerate(zip(fuel, sensor))]
    p = write(tmp_path, lines)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # -0.0 lies outside the sensor's range
        log = read_event_log(p)
    ref = list(csv.reader(lines[1:]))
    np.testing.assert_array_equal(log.event, [float(r[0]) for r in ref])
    np.testing.assert_array_equal(log.fuel_mg, [float(r[4]) for r in ref])
    want = np.array([float(r[5]) if r[5].strip() else np.nan for r in ref])
    want[(want < 5) | (want > 30)] = np.nan
    np.testing.assert_array_equal(log.afr_sensor, want)


def test_a_column_is_formatted_as_its_cells_one_by_one():
    """format_column (one pass per column, for the writers) is format_number per value, and
    str(int(v)) for integer columns: NaN, infinities, signed zeros, tiny and huge values."""
    from afrjax.data.csvtable import format_column, format_number

    rng = np.random.default_rng(0)
    x = np.concatenate([rng.normal(size=50) * 10.0 ** rng.integers(-300, 300, 50),
                        [np.nan, np.inf, -np.inf, 0.0, -0.0, 5e-324, 1.7976931348623157e308, 14.6, 0.1 + 0.2]])
    assert format_column(x) == [format_number(v) for v in x]
    x32 = np.float32([14.6, 0.1, np.nan, -0.0, 1e-30])
    assert format_column(x32) == [format_number(v) for v in x32]
    k = np.array([0.0, 3.0, 12.0, 4800.0])
    assert format_column(k, integer=True) == [str(int(v)) for v in k]
    assert format_column(np.arange(5), integer=True) == ["0", "1", "2", "3", "4"]
