"""Air charge from the intake-valve open duration (paper eqs. 4-9).

The engine's air mass flow is a cubic in the intake-valve open duration ``d`` [deg CA],
fitted at one speed (the paper's eq. 8 at 1600 rpm is the default). At another speed the
flow is scaled by ``speed_rpm / airflow_speed_rpm`` (constant volumetric efficiency), so
the air charge per cycle does not change with speed unless a fit for that speed is given.

The air mass per cylinder and cycle is ``m_ac,i = Kbar (1 + K_i) m_dot(d_i)`` with
``Kbar = 1e6/3600 * 120 / (n * n_cyl)`` mg per (kg/h). (The paper's eq. 6 prints
``n_cyl / (30 n)``; the units give ``1 / (30 n n_cyl)`` kg per (kg/h), which is this Kbar.)
"""
from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ..paper import PAPER_AIRFLOW_COEFFS, PAPER_AIRFLOW_RANGE_DEG, PAPER_AIRFLOW_SPEED_RPM  # noqa: F401 (re-exported)


def airflow_kg_h(ivo_duration_deg, coeffs, speed_rpm=PAPER_AIRFLOW_SPEED_RPM,
                 airflow_speed_rpm=PAPER_AIRFLOW_SPEED_RPM):
    """Engine air mass flow [kg/h] for an intake-valve open duration.

    **Arguments:** ``ivo_duration_deg`` [deg CA], any shape; ``coeffs``: shape (4,), the
    cubic's coefficients, highest power first; ``speed_rpm``: engine speed (broadcasts);
    ``airflow_speed_rpm``: the speed the cubic was fitted at.

    **Returns:** air mass flow [kg/h], the broadcast shape.
    """
    coeffs = jnp.asarray(coeffs)
    d = jnp.asarray(ivo_duration_deg)
    flow = ((coeffs[0] * d + coeffs[1]) * d + coeffs[2]) * d + coeffs[3]
    return flow * (jnp.asarray(speed_rpm) / airflow_speed_rpm)


def kbar_mg_per_kg_h(speed_rpm, n_cyl: int = 4):
    """Unit factor from engine air flow [kg/h] to air per cylinder and cycle [mg]."""
    return 1e6 / 3600.0 * event_period_s(jnp.asarray(speed_rpm), n_cyl)


def event_period_s(speed_rpm, n_cyl: int = 4):
    """Time between two exhaust events, ``Ts = 120 / (n * n_cyl)`` [s].

    Keeps its input's kind: a JAX array (a tracer included) gives a JAX array; a Python or
    numpy number or array gives numpy float64, so host-side bookkeeping (delays in events,
    scheduling, figures) stays float64 whether or not ``jax_enable_x64`` is on.
    ``speed_rpm`` has any shape; the result has the same.
    """
    if isinstance(speed_rpm, jax.Array):
        return 120.0 / (speed_rpm * n_cyl)
    return 120.0 / (np.asarray(speed_rpm, dtype=float) * n_cyl)


def air_charge_mg(ivo_duration_deg, K_cyl, coeffs, speed_rpm, airflow_speed_rpm=PAPER_AIRFLOW_SPEED_RPM,
                  n_cyl: int = 4):
    """Air trapped per cylinder and cycle, ``Kbar (1 + K_i) m_dot(d_i)`` [mg] (eq. 9).

    All arguments broadcast; ``K_cyl`` is the charge deviation of the cylinder concerned.
    """
    flow = airflow_kg_h(ivo_duration_deg, coeffs, speed_rpm, airflow_speed_rpm)
    return kbar_mg_per_kg_h(speed_rpm, n_cyl) * (1.0 + jnp.asarray(K_cyl)) * flow


def airflow_slope(ivo_duration_deg, coeffs, speed_rpm=PAPER_AIRFLOW_SPEED_RPM,
                  airflow_speed_rpm=PAPER_AIRFLOW_SPEED_RPM):
    """d(m_dot)/d(d) [kg/h per deg CA]: the local gain of air flow on valve duration."""
    c = jnp.asarray(coeffs)
    d = jnp.asarray(ivo_duration_deg)
    return (3 * c[0] * d * d + 2 * c[1] * d + c[2]) * (jnp.asarray(speed_rpm) / airflow_speed_rpm)


def airflow_peak_deg(coeffs) -> float:
    """The duration [deg CA] where the cubic peaks (the local maximum), or NaN if none."""
    a, b, c, _ = (float(x) for x in coeffs)
    roots = np.roots([3 * a, 2 * b, c])
    real = [r.real for r in roots if abs(r.imag) < 1e-12 and 6 * a * r.real + 2 * b < 0]
    return float(real[0]) if real else float("nan")


def air_range(coeffs, lo_deg: float, hi_deg: float, ref_deg: float) -> float:
    """The cubic's air range over durations ``[lo_deg, hi_deg]`` [deg CA], relative to its
    air at ``ref_deg``: ``(max - min) / air(ref_deg)`` (numpy; the speed scale cancels)."""
    d = np.linspace(float(lo_deg), float(hi_deg), 401)
    f = np.polyval(np.asarray(coeffs, dtype=float), d)
    return float((f.max() - f.min()) / np.polyval(np.asarray(coeffs, dtype=float), float(ref_deg)))


def widen_to_air_range(coeffs, lo_deg: float, hi_deg: float, ref_deg: float, target: float,
                       limits_deg: tuple[float, float], step_deg: float = 0.25) -> tuple[float, float]:
    """The duration interval ``[lo_deg, hi_deg]`` [deg CA] widened equally on both sides
    until the cubic's air over it spans at least ``target`` (:func:`air_range`, relative to
    ``ref_deg``); never narrowed. Each side stops at ``limits_deg`` and at the cubic's
    turning point beyond it (past a turning point a duration adds no air range), the other
    side then goes on alone. Returns ``(lo_deg, hi_deg)``; unchanged where the range already
    suffices, at the stops where even they do not reach it."""
    a, b, c, _ = (float(x) for x in coeffs)
    turns = [float(r.real) for r in np.roots([3 * a, 2 * b, c]) if abs(r.imag) < 1e-12]
    stop_lo = max([float(limits_deg[0])] + [t for t in turns if t <= lo_deg])
    stop_hi = min([float(limits_deg[1])] + [t for t in turns if t >= hi_deg])
    lo, hi = float(lo_deg), float(hi_deg)
    while air_range(coeffs, lo, hi, ref_deg) < target and (lo > stop_lo or hi < stop_hi):
        lo, hi = max(lo - step_deg, stop_lo), min(hi + step_deg, stop_hi)
    return float(lo), float(hi)


def fit_airflow_cubic(ivo_duration_deg, airflow_kg_h_measured):
    """Least-squares cubic fit of air flow against duration (the paper's Fig. 4).

    **Returns:** ``(coeffs, max_rel_error)``: coefficients highest power first, and the
    maximum relative error of the fit over the given points.
    """
    d = np.asarray(ivo_duration_deg, dtype=float)
    m = np.asarray(airflow_kg_h_measured, dtype=float)
    coeffs = np.polyfit(d, m, 3)
    rel = np.abs(np.polyval(coeffs, d) - m) / np.abs(m)
    return coeffs, float(rel.max())


class AirflowFit(NamedTuple):
    """A bench fit (:func:`fit_airflow`). **Fields:** ``coeffs``: shape (4,), kg/h, highest
    power first; ``speed_rpm``: the bench's speed; ``range_deg``: ``(low, high)`` of the
    durations; ``rel_error``: shape (n,), the fit's relative error per point;
    ``max_rel_error``."""

    coeffs: np.ndarray
    speed_rpm: float
    range_deg: tuple[float, float]
    rel_error: np.ndarray
    max_rel_error: float

    def to_dict(self) -> dict:
        """The ``airflow_*`` keys of an AIRFLOW.json / PARAMS.json."""
        return {"airflow_coeffs": [float(x) for x in self.coeffs],
                "airflow_speed_rpm": float(self.speed_rpm),
                "airflow_range_deg": [float(x) for x in self.range_deg],
                "max_rel_error": float(self.max_rel_error)}


def fit_airflow(ivo_duration_deg, airflow_kg_h_measured, speed_rpm: float) -> AirflowFit:
    """The paper's Fig. 4 fit of bench points (:func:`fit_airflow_cubic`), with its range.

    **Arguments:** ``ivo_duration_deg``, ``airflow_kg_h_measured``: shape (n,), n >= 4
    distinct durations; ``speed_rpm``: the bench's speed (the cubic's ``airflow_speed_rpm``).
    """
    d = np.asarray(ivo_duration_deg, dtype=float)
    m = np.asarray(airflow_kg_h_measured, dtype=float)
    coeffs, max_rel = fit_airflow_cubic(d, m)
    rel = (np.polyval(coeffs, d) - m) / m
    return AirflowFit(np.asarray(coeffs), float(speed_rpm), (float(d.min()), float(d.max())), rel, max_rel)
