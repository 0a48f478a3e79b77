"""Time-based measurements (ASAM MDF4/MDF3, time-based CSV) resampled to exhaust events.

A test bench or vehicle logger records channels against time, each at its own rate. This
module reads such a file into a :class:`Measurement` (named channels, each with its own time
stamps) and resamples it crank-synchronously into an :class:`~afrjax.data.eventlog.EventLog`:

1. **Event instants**: from a crank-angle channel (0..720 deg CA, wrapping; an exhaust BDC
   every 180 deg from ``channels.exhaust_bdc_deg``), else from a trigger channel (a rising
   edge at every exhaust BDC), else by integrating engine speed from
   ``channels.reference_time_s`` (with a warning: the instants drift with any speed error).
2. **Exhausting cylinder**: from the crank angle, or from ``channels.phase_offset`` and the
   firing order.
3. **Channels at the events**: the sensor (read ``channels.sample_phase_deg`` after the
   exhaust BDC, the log's ``sample_phase_deg`` column) and speed interpolated linearly; commanded inputs
   (fuel or pulse width, valve durations) held, read ``channels.input_lead_deg`` before the
   event (the cylinder's intake). A sensor sample in a gap (farther than ``max_gap_s`` from
   a neighbour) or NaN becomes NaN in ``afr_sensor``: nothing is invented.
4. **The load**: the valve durations (``channels.ivo_duration*``, the log's
   ``ivo_duration_deg``), or on a conventional engine the ECU's air charge
   (``channels.air_mg``, held like a command) or a mass-air-flow channel (``channels.maf``
   [``channels.maf_unit``], interpolated at the intake and converted to mg per cylinder and
   cycle at the event's speed, :func:`maf_to_air_mg`): the log's ``air_mg``.

The channel map is the ``channels`` config section. MDF needs the optional ``asammdf``
package (``pip install afrjax[mdf]``).
"""
from __future__ import annotations

import gc
import math
import os
import sys
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import AfrjaxError, AfrjaxWarning
from .csvtable import parse_number, read_csv_table
from .eventlog import EventLog, LogSpec, format_firing_order, validate_event_arrays

MDF_SUFFIXES = (".mf4", ".mdf", ".dat", ".mf3")


@dataclass(frozen=True)
class Channel:
    """One channel: ``samples`` at ``time_s`` (both shape (n,)), with its unit."""

    name: str
    time_s: np.ndarray
    samples: np.ndarray
    unit: str = ""


@dataclass(frozen=True)
class Measurement:
    channels: dict[str, Channel]
    source: str = "<memory>"
    meta: dict[str, str] = field(default_factory=dict)

    def get(self, name: str, what: str) -> Channel:
        if name not in self.channels:
            known = ", ".join(sorted(self.channels)[:12])
            raise AfrjaxError(f"{self.source}: channel {name!r} ({what}) not in the file "
                              f"(channels: {known}{', ...' if len(self.channels) > 12 else ''})")
        return self.channels[name]


def is_mdf(path: str | os.PathLike) -> bool:
    p = Path(path)
    if p.suffix.lower() in MDF_SUFFIXES:
        return True
    try:
        with open(p, "rb") as fh:
            return fh.read(3) == b"MDF"
    except OSError:
        return False


def _quiet_unraisable():
    """asammdf's destructor complains about half-opened files; keep the user's screen clean."""
    old = sys.unraisablehook
    sys.unraisablehook = lambda *_: None
    return old


def read_mdf(path: str | os.PathLike) -> Measurement:
    """Read every numeric channel of an MDF4/MDF3 file (through ``asammdf``)."""
    name = str(path)
    if not Path(path).is_file():
        raise AfrjaxError(f"{name}: no such file")
    try:
        from asammdf import MDF
    except ImportError:
        raise AfrjaxError(f"{name}: reading MDF needs asammdf: pip install 'afrjax[mdf]'") from None
    old = _quiet_unraisable()
    problem = None
    channels: dict[str, Channel] = {}
    try:
        try:
            mdf = MDF(name)
        except Exception as exc:  # asammdf raises many kinds for bad files
            msg = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
            problem = ("not an MDF file" if "magic" in msg or "not a valid" in msg
                       else f"unreadable or truncated MDF file ({msg})")
            mdf = None
        if mdf is not None:
            try:
                for ch_name in mdf.channels_db:
                    if ch_name in ("time", "t") or ch_name.startswith("$"):
                        continue
                    try:
                        sig = mdf.get(ch_name)
                    except Exception as exc:
                        msg = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
                        problem = f"channel {ch_name!r} cannot be read, the file may be truncated ({msg})"
                        break
                    if sig.samples.dtype.kind in "fiub":
                        channels[ch_name] = Channel(ch_name, np.asarray(sig.timestamps, float),
                                                    np.asarray(sig.samples, float), str(sig.unit or ""))
            finally:
                mdf.close()
        mdf = None
        gc.collect()  # the half-opened reader's destructor runs here, quietly
    finally:
        sys.unraisablehook = old
    if problem:
        raise AfrjaxError(f"{name}: {problem}")
    if not channels:
        raise AfrjaxError(f"{name}: no numeric channels in the MDF file")
    return Measurement(channels, name, {"format": "MDF"})


def read_timed_csv(path: str | os.PathLike, time_column: str = "time_s") -> Measurement:
    """Read a time-based CSV: a time column and one column per channel.

    Channels at lower rates leave cells empty on the rows where they have no sample.
    """
    csv_table = read_csv_table(path)
    name, header = csv_table.name, csv_table.header
    if time_column not in header:
        raise AfrjaxError(f"{name}: no time column {time_column!r} (set channels.time)")
    line_nos = [ln for ln, _ in csv_table.rows]
    table = np.full((len(csv_table.rows), len(header)), np.nan)
    for i, (line_no, r) in enumerate(csv_table.rows):
        for j, cell in enumerate(r):
            cell = cell.strip()
            if cell:
                table[i, j] = parse_number(cell, name, line_no, header[j])
    t = table[:, header.index(time_column)]
    if np.isnan(t).any():
        raise AfrjaxError(f"{name}, line {line_nos[int(np.argmax(np.isnan(t)))]}: empty time cell")
    if np.any(np.diff(t) < 0):
        raise AfrjaxError(f"{name}, line {line_nos[int(np.argmax(np.diff(t) < 0)) + 1]}: time runs backwards")
    channels = {}
    for j, col in enumerate(header):
        if col == time_column:
            continue
        have = ~np.isnan(table[:, j])
        channels[col] = Channel(col, t[have], table[have, j])
    return Measurement(channels, name, {"format": "CSV (time-based)"})


def read_measurement(path: str | os.PathLike, time_column: str = "time_s") -> Measurement:
    """MDF (by suffix or magic bytes) or time-based CSV (its time in ``time_column``)."""
    return read_mdf(path) if is_mdf(path) else read_timed_csv(path, time_column)


# --- resampling ---------------------------------------------------------------------------

def _sorted_channel(ch: Channel, source: str) -> Channel:
    if ch.time_s.size < 2:
        raise AfrjaxError(f"{source}: channel {ch.name!r} has fewer than 2 samples")
    if np.any(np.diff(ch.time_s) < 0):
        raise AfrjaxError(f"{source}: channel {ch.name!r} has time stamps that run backwards")
    return ch


def _unwrap_crank(ch: Channel, source: str) -> np.ndarray:
    """Unwrapped crank angle; a step back that is not a 720 deg wrap is an error."""
    a = ch.samples
    if np.isnan(a).any():
        raise AfrjaxError(f"{source}: channel {ch.name!r} (crank angle) has missing samples")
    d = np.diff(a)
    wraps = d < -360.0
    back = (d < 0) & ~wraps
    if back.any():
        i = int(np.argmax(back))
        raise AfrjaxError(f"{source}: channel {ch.name!r} (crank angle) runs backwards at "
                          f"t = {ch.time_s[i + 1]:.6g} s ({a[i]:.1f} -> {a[i + 1]:.1f} deg)")
    return a + 720.0 * np.concatenate([[0], np.cumsum(wraps)])


def _events_from_crank(ch: Channel, bdc_deg: float, n_cyl: int, source: str):
    theta = _unwrap_crank(ch, source)
    first = math.ceil((theta[0] - bdc_deg) / 180.0)
    last = math.floor((theta[-1] - bdc_deg) / 180.0)
    m = np.arange(first, last + 1)
    times = np.interp(bdc_deg + 180.0 * m, theta, ch.time_s)
    return times, np.mod(m, n_cyl)


def _events_from_trigger(ch: Channel, threshold: float, offset: int, n_cyl: int):
    x = ch.samples
    up = np.nonzero((x[:-1] < threshold) & (x[1:] >= threshold))[0]
    frac = (threshold - x[up]) / (x[up + 1] - x[up])
    times = ch.time_s[up] + frac * (ch.time_s[up + 1] - ch.time_s[up])
    return times, np.mod(offset + np.arange(len(times)), n_cyl)


def _events_from_speed(ch: Channel, t_ref: float, offset: int, n_cyl: int, source: str):
    t, n = ch.time_s, ch.samples
    if np.isnan(n).any() or np.any(n <= 0):
        raise AfrjaxError(f"{source}: channel {ch.name!r} (speed) has missing or non-positive samples")
    if not t[0] <= t_ref <= t[-1]:
        raise AfrjaxError(f"{source}: channels.reference_time_s={t_ref:g} lies outside the speed "
                          f"channel's time span [{t[0]:g}, {t[-1]:g}] s")
    deg = np.concatenate([[0.0], np.cumsum(0.5 * (n[1:] + n[:-1]) * np.diff(t))]) * 6.0  # rpm*s -> deg
    deg_ref = np.interp(t_ref, t, deg)
    m = np.arange(math.ceil((deg[0] - deg_ref) / 180.0), math.floor((deg[-1] - deg_ref) / 180.0) + 1)
    times = np.interp(deg_ref + 180.0 * m, deg, t)
    warnings.warn(f"{source}: event instants integrated from engine speed alone; they drift "
                  f"with any speed error ({len(times)} events over {t[-1] - t[0]:.3g} s); "
                  f"log a crank-angle or trigger channel if you can", AfrjaxWarning, stacklevel=3)
    return times, np.mod(offset + m, n_cyl)


def _interp_with_gaps(ch: Channel, times: np.ndarray, max_gap_s: float) -> np.ndarray:
    """Linear interpolation; NaN where a neighbour is NaN, in a gap, or outside the channel."""
    t, x = ch.time_s, ch.samples
    gap = max_gap_s if max_gap_s > 0 else 3.0 * float(np.median(np.diff(t)))
    j = np.searchsorted(t, times, side="right")
    inside = (j > 0) & (j < len(t)) | (times == t[-1])
    j = np.clip(j, 1, len(t) - 1)
    t0, t1, x0, x1 = t[j - 1], t[j], x[j - 1], x[j]
    w = np.where(t1 > t0, (times - t0) / np.where(t1 > t0, t1 - t0, 1.0), 0.0)
    out = x0 + w * (x1 - x0)
    bad = ~inside | np.isnan(x0) | np.isnan(x1) | (t1 - t0 > gap)
    return np.where(bad, np.nan, out)


def _hold(ch: Channel, times: np.ndarray) -> np.ndarray:
    """The last valid sample at or before each time (NaN before the first)."""
    ok = ~np.isnan(ch.samples)
    t, x = ch.time_s[ok], ch.samples[ok]
    j = np.searchsorted(t, times, side="right") - 1
    return np.where(j >= 0, x[np.clip(j, 0, None)], np.nan)


#: kg/h per unit of a mass-air-flow channel (``channels.maf_unit``)
MAF_UNITS_KG_H = {"kg/h": 1.0, "g/s": 3.6}


def maf_to_air_mg(maf, unit: str, speed_rpm, n_cyl: int) -> np.ndarray:
    """Mass air flow [``unit``: kg/h or g/s] -> air per cylinder and cycle [mg] at the speed
    ``speed_rpm`` [rpm] (:func:`~afrjax.plant.airflow.kbar_mg_per_kg_h`). Shapes broadcast."""
    from ..plant.airflow import kbar_mg_per_kg_h

    if unit not in MAF_UNITS_KG_H:
        raise AfrjaxError(f"channels.maf_unit must be one of {', '.join(MAF_UNITS_KG_H)}, got {unit!r}")
    return np.asarray(maf, float) * MAF_UNITS_KG_H[unit] * np.asarray(kbar_mg_per_kg_h(np.asarray(speed_rpm, float), n_cyl))


def resample_to_events(meas: Measurement, channels, spec: LogSpec) -> EventLog:
    """Resample a time-based measurement into an event log (see the module docstring).

    ``channels``: the channel map (the ``channels`` config section's fields); ``spec``: the
    engine and sensor the log is for."""
    ch = channels
    src = meas.source
    n_cyl = spec.n_cyl
    fo = np.asarray(spec.firing_order)
    speed = _sorted_channel(meas.get(ch.speed, "engine speed, channels.speed"), src)
    if ch.crank_angle:
        crank = _sorted_channel(meas.get(ch.crank_angle, "crank angle, channels.crank_angle"), src)
        times, phase = _events_from_crank(crank, ch.exhaust_bdc_deg, n_cyl, src)
        method = f"crank angle {ch.crank_angle!r}"
    elif ch.trigger:
        trig = _sorted_channel(meas.get(ch.trigger, "BDC trigger, channels.trigger"), src)
        times, phase = _events_from_trigger(trig, ch.trigger_threshold, ch.phase_offset, n_cyl)
        method = f"trigger {ch.trigger!r}"
    else:
        times, phase = _events_from_speed(speed, ch.reference_time_s, ch.phase_offset, n_cyl, src)
        method = f"speed {ch.speed!r} integrated from t = {ch.reference_time_s:g} s"
    if len(times) < n_cyl:
        raise AfrjaxError(f"{src}: fewer than one cycle of exhaust events found ({len(times)}, from {method})")
    cylinder = fo[phase]
    speed_ev = np.interp(times, speed.time_s, speed.samples)
    # commanded inputs are read input_lead_deg before each event (the cylinder's intake)
    lead_s = ch.input_lead_deg / (6.0 * np.maximum(speed_ev, 1.0))
    t_in = times - lead_s
    if ch.pulse_width_ms:
        pw = _sorted_channel(meas.get(ch.pulse_width_ms, "injection pulse width, channels.pulse_width_ms"), src)
        fuel = ch.injector_flow_mg_per_ms * (_hold(pw, t_in) - ch.injector_dead_time_ms)
    else:
        fuel = _hold(_sorted_channel(meas.get(ch.fuel_mg, "fuel mass, channels.fuel_mg"), src), t_in)
    air = ivo = None
    if getattr(ch, "air_mg", ""):  # the charge air path: the ECU's charge, or the air flow converted
        air = _hold(_sorted_channel(meas.get(ch.air_mg, "air charge, channels.air_mg"), src), t_in)
    elif getattr(ch, "maf", ""):
        air = maf_to_air_mg(_interp_with_gaps(_sorted_channel(meas.get(ch.maf, "mass air flow, channels.maf"), src),
                                              t_in, ch.max_gap_s), ch.maf_unit, speed_ev, n_cyl)
    elif ch.ivo_duration_current:
        cur = _sorted_channel(meas.get(ch.ivo_duration_current, "current cylinder's valve duration, "
                                       "channels.ivo_duration_current"), src)
        ivo = _hold(cur, t_in)
    else:
        per_cyl = np.stack([_hold(_sorted_channel(meas.get(name, f"valve duration of cylinder {i + 1}, "
                                                            f"channels.ivo_duration"), src), t_in)
                            for i, name in enumerate(ch.ivo_duration)])
        ivo = per_cyl[cylinder - 1, np.arange(len(times))]
    afr_cyl = None
    if ch.afr_cylinder:
        per_cyl = np.stack([_interp_with_gaps(_sorted_channel(meas.get(name, f"true A/F of cylinder {i + 1}"), src),
                                              times, ch.max_gap_s) for i, name in enumerate(ch.afr_cylinder)])
        afr_cyl = per_cyl[cylinder - 1, np.arange(len(times))]
    phase_deg = float(getattr(ch, "sample_phase_deg", 0.0))
    extra_phases = [float(v) for v in getattr(ch, "extra_sample_phases_deg", ())]
    deg_per_s = 6.0 * np.maximum(speed_ev, 1.0)
    t_sensor = times + phase_deg / deg_per_s  # the sampling instants
    if ch.afr_sensor:
        sens = _sorted_channel(meas.get(ch.afr_sensor, "A/F sensor, channels.afr_sensor"), src)
        med = float(np.nanmedian(sens.samples))
        if not 5.0 <= med <= 30.0:
            raise AfrjaxError(f"{src}: channel {ch.afr_sensor!r} (A/F) has median {med:.4g}, not an A/F "
                              f"(5..30); a lambda channel goes in channels.lambda_sensor")
        afr = _interp_with_gaps(sens, t_sensor, ch.max_gap_s)
        extra = [_interp_with_gaps(sens, times + p / deg_per_s, ch.max_gap_s) for p in extra_phases]
    else:
        sens = _sorted_channel(meas.get(ch.lambda_sensor, "lambda sensor, channels.lambda_sensor"), src)
        med = float(np.nanmedian(sens.samples))
        if not 0.3 <= med <= 3.0:
            hint = " (looks like percent)" if 30 <= med <= 300 else (" (looks like A/F; use channels.afr_sensor)"
                                                                     if 5 <= med <= 30 else "")
            raise AfrjaxError(f"{src}: channel {ch.lambda_sensor!r} (lambda) has median {med:.4g}, not a "
                              f"lambda ratio (0.3..3){hint}")
        afr = _interp_with_gaps(sens, t_sensor, ch.max_gap_s) * spec.stoich_afr
        extra = [_interp_with_gaps(sens, times + p / deg_per_s, ch.max_gap_s) * spec.stoich_afr
                 for p in extra_phases]
    # keep the span where every input is known (commanded inputs start at their first sample)
    ok = ~(np.isnan(fuel) | np.isnan(ivo if air is None else air) | np.isnan(speed_ev))
    if not ok.any():
        raise AfrjaxError(f"{src}: no exhaust event has speed, fuel and {'valve duration' if air is None else 'air charge'} "
                          f"all known")
    first, last = int(np.argmax(ok)), len(ok) - int(np.argmax(ok[::-1]))
    if not ok[first:last].all():
        k = first + int(np.argmax(~ok[first:last]))
        raise AfrjaxError(f"{src}: an input is missing at the event at t = {times[k]:.6g} s")
    sl = slice(first, last)
    n = last - first
    meta = {"afrjax": "event log", "source": str(src), "imported_from": meas.meta.get("format", ""),
            "event_instants": method, "firing_order": format_firing_order(fo)}
    arrays = {"event": np.arange(n, dtype=float), "cylinder": cylinder[sl].astype(float),
              "speed_rpm": speed_ev[sl], "fuel_mg": fuel[sl], "afr_sensor": afr[sl], "time_s": times[sl]}
    if air is None:
        arrays["ivo_duration_deg"] = ivo[sl]
    else:
        arrays["air_mg"] = air[sl]
    if afr_cyl is not None:
        arrays["afr_cylinder"] = afr_cyl[sl]
    if phase_deg != 0.0 or extra_phases:
        arrays["sample_phase_deg"] = np.full(n, phase_deg)
    for j, (p, y) in enumerate(zip(extra_phases, extra)):
        arrays[f"afr_sensor_{j + 2}"], arrays[f"sample_phase_deg_{j + 2}"] = y[sl], np.full(n, p)
    labels = [f"event at t = {t:.6g} s" for t in times[sl]]
    return validate_event_arrays(arrays, str(src), labels, firing_order=tuple(int(c) for c in fo),
                                 meta=meta, ivo_range_deg=tuple(spec.ivo_range_deg),
                                 afr_range=tuple(spec.afr_range))


def import_measurement(path: str | os.PathLike, channels, spec: LogSpec) -> EventLog:
    """Read a measurement file and resample it to exhaust events."""
    return resample_to_events(read_measurement(path, channels.time), channels, spec)
