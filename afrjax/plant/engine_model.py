"""The crank-angle reference engine: exhaust pulses, junction, delay and sensor, in JAX.

A stand-in for the paper's GT-Power model, with physics the event model only approximates.
Per cylinder and cycle the trapped air comes from the intake-valve open duration (eq. 8
cubic at the speed, ``Kbar``, ``K_i``) with cycle-to-cycle scatter, the fuel from the
injector (with optional deviations) -- :func:`make_cycle_inputs`. Then, in crank-angle steps
of ``crank_step_deg`` (:func:`simulate_engine`):

1. each cylinder's exhaust mass (air + fuel of its cycle) flows out over its exhaust-valve
   opening as a blowdown pulse and a displacement phase (:mod:`afrjax.plant.pulses`),
   shifted by the cylinder's runner transport delay ``runner_delay_deg``;
2. a well-stirred junction volume with linear outflow ``mass / tau`` mixes the gas by mass:
   it integrates the total mass ``M`` and the fuel-derived mass ``F`` exactly over each
   step (inflow constant within a step), and its outflow has the fuel fraction ``F / M``,
   i.e. the A/F ``(M - F) / F`` -- mixing in fuel fraction, not in A/F;
3. the gas reaches the sensor after a transport delay (linear interpolation on the step
   grid, also across speed and load changes);

Both are volumes passed by the exhaust flow (:func:`flow_ratio`): with the cycle's exhaust
volume flow ``Q`` (its exhaust mass per cycle times cycles per second, at constant
density) relative to the reference flow ``Q_ref`` (``flow_reference_mg_per_s``), raised
to ``flow_exponent`` (1: volume / flow; 0: constant in seconds), ``r = (Q / Q_ref)^e``,
the junction's residence time is ``junction_time_constant_s / r`` and the transport delay
is the time in which ``sensor_delay_s`` seconds' worth of reference flow passes:
``int_{t-D}^{t} r dt = sensor_delay_s`` (plug flow; ``D = sensor_delay_s / r`` at a steady
point). ``r`` is held over each cycle window;
4. the sensor is a continuous first-order lag on the A/F, integrated exactly over each step
   for an input linear within the step;
5. it is sampled once per exhaust event, ``sample_phase_deg`` after each exhaust BDC; noise,
   an offset and a linear drift are added to the reading.

Structure: one ``lax.scan`` over engine cycles (720 deg CA windows that start at the first
sample instant of the cycle), and inside it one ``lax.scan`` over the crank-angle steps of
the junction. One window is the reusable step :func:`engine_step` (state
:class:`EngineState` in, the inputs of cycles ``c-1, c, c+1`` in, the window's samples out),
so a closed loop (:mod:`afrjax.control`) can decide the inputs window by window. The pulse tables, the delay's interpolation indices and the sensor's
per-event kernel are computed per cycle, vectorised; the step scan only carries the two
junction masses. The simulation starts with ``warmup_cycles`` unlogged cycles on the first
cycle's inputs (:func:`engine_init`), so the log starts (approximately) in periodic steady
state. :func:`engine_init` and :func:`engine_step` are the plant's init/step pair
(:class:`EngineCyclePlant` is the cycle-plant protocol over them, as the closed loop runs it).

Exhaust phase ``p`` (0..n_cyl-1) is cylinder ``firing_order[p]``; event ``k`` is phase
``k % n_cyl`` of cycle ``k // n_cyl``; its exhaust BDC lies ``k * 720 / n_cyl`` deg CA after
event 0's.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from . import airflow as _airflow
from .firing_order import FiringOrder
from .pulses import PulseShape, pulse_cdf

#: Cycle offsets whose pulses can reach a cycle's window (pulse angles within
#: [-180, 360] deg CA of BDC, runner delays within [0, 180], |sample phase| < 720 / n_cyl).
_OFFSETS = (-1, 0, 1)


class EngineParams(NamedTuple):
    """Physical parameters of the reference engine (a pytree; leaves may carry batch axes).

    **Fields:**
    - ``K``: shape (n_cyl,), charge deviation of each cylinder, cylinder-number order.
    - ``injector_deviation``: shape (n_cyl,), relative fuel deviation, cylinder order.
    - ``airflow_coeffs``: shape (4,), the eq. 8 cubic [kg/h], highest power first.
    - ``airflow_speed_rpm``: the speed the cubic was fitted at [rpm].
    - ``charge_scatter_std``: relative cycle-to-cycle scatter of the trapped air (std).
    - ``runner_delay_deg``: shape (n_cyl,), runner transport delay to the junction
      [deg CA], cylinder order.
    - ``pulse``: :class:`~afrjax.plant.pulses.PulseShape`.
    - ``junction_time_constant_s``: residence time of the stirred junction volume at the
      reference flow [s].
    - ``sensor_time_constant_s``: the sensor's first-order lag [s].
    - ``sensor_delay_s``: transport delay from the junction to the sensor at the reference
      flow [s].
    - ``sample_phase_deg``: sample instant after each exhaust BDC [deg CA].
    - ``noise_std``: white noise on the reading [A/F]; ``offset_afr``: constant offset
      [A/F]; ``drift_afr_per_s``: linear drift from the first sample [A/F per s].
    - ``flow_reference_mg_per_s``: the exhaust mass flow at which the junction time
      constant and the sensor delay hold [mg/s]; ``flow_exponent``: the law's exponent
      (1: residence time and delay = volume / volume flow; 0: constant in seconds).
    """

    K: jax.Array
    injector_deviation: jax.Array
    airflow_coeffs: jax.Array
    airflow_speed_rpm: jax.Array
    charge_scatter_std: jax.Array
    runner_delay_deg: jax.Array
    pulse: PulseShape
    junction_time_constant_s: jax.Array
    sensor_time_constant_s: jax.Array
    sensor_delay_s: jax.Array
    sample_phase_deg: jax.Array
    noise_std: jax.Array
    offset_afr: jax.Array
    drift_afr_per_s: jax.Array
    flow_reference_mg_per_s: jax.Array
    flow_exponent: jax.Array


def flow_ratio(params: EngineParams, total_mg, speed_rpm):
    """``r = (Q / Q_ref)^flow_exponent`` of cycles: ``Q`` = the cycle's exhaust mass (all
    phases) times its cycles per second ``speed / 120`` [mg/s].

    **Arguments:** ``total_mg``: shape (..., n_cyl), exhaust mass (air + fuel) per phase
    [mg]; ``speed_rpm``: shape (...). **Returns:** shape (...). The junction's residence
    time is ``junction_time_constant_s / r``; the delay's plug flow passes ``r`` seconds of
    reference flow per second.
    """
    q = jnp.sum(jnp.asarray(total_mg), axis=-1) * jnp.asarray(speed_rpm) / 120.0
    return (q / params.flow_reference_mg_per_s) ** params.flow_exponent


@dataclass(frozen=True)
class EngineGrid:
    """Static (shape-defining) settings of a simulation; hashable, for ``jit``.

    **Fields:** ``firing_order`` (cylinder numbers); ``crank_step_deg`` (must divide
    720 / n_cyl); ``history_cycles``: cycles of junction history kept for the sensor delay
    (see :func:`history_cycles_for`; a delay reaching further back reads the oldest
    value kept); ``warmup_cycles``: unlogged cycles on the first
    cycle's inputs; ``unroll``: unrolling of the crank-angle step scan.
    """

    firing_order: tuple[int, ...] = (1, 3, 4, 2)
    crank_step_deg: float = 1.0
    history_cycles: int = 2
    warmup_cycles: int = 10
    unroll: int = 4

    @property
    def n_cyl(self) -> int:
        return len(self.firing_order)

    @property
    def steps_per_event(self) -> int:
        steps = 720.0 / self.n_cyl / self.crank_step_deg
        if abs(steps - round(steps)) > 1e-9 or round(steps) < 1:
            raise ValueError(f"crank_step_deg={self.crank_step_deg} does not divide {720.0 / self.n_cyl:g}")
        return int(round(steps))

    @property
    def steps_per_cycle(self) -> int:
        return self.n_cyl * self.steps_per_event


def history_cycles_for(sensor_delay_s: float, max_speed_rpm: float) -> int:
    """Cycles of junction history a delay of ``sensor_delay_s`` (real seconds) needs at the
    highest speed."""
    return int(math.ceil(float(sensor_delay_s) * float(max_speed_rpm) / 120.0 + 1e-9)) + 1


def history_cycles_needed(params: EngineParams, total_mg, speed_rpm, margin: float = 0.05) -> int:
    """Cycles of junction history the flow-scaled delay needs over these cycles (eager):
    the largest ``sensor_delay_s / r`` in cycles (:func:`flow_ratio`), ``margin`` more for
    the charge scatter, plus one.

    **Arguments:** ``total_mg``: shape (n_cycles, n_cyl) [mg]; ``speed_rpm``: shape (n_cycles,).
    """
    r = np.asarray(flow_ratio(params, total_mg, speed_rpm), dtype=float)
    per_cycle = np.asarray(speed_rpm, dtype=float) / 120.0 / r
    cycles = float(params.sensor_delay_s) * float(np.max(per_cycle)) * (1.0 + margin)
    return int(math.ceil(cycles + 1e-9)) + 1


class CycleInputs(NamedTuple):
    """Per-cycle inputs of the engine, in exhaust-phase order.

    **Fields:** ``air_mg``: shape (n_cycles, n_cyl), air trapped in the cylinder of each
    phase [mg]; ``fuel_mg``: shape (n_cycles, n_cyl), fuel delivered [mg]; ``speed_rpm``:
    shape (n_cycles,), engine speed, held over each cycle [rpm].
    """

    air_mg: jax.Array
    fuel_mg: jax.Array
    speed_rpm: jax.Array


class StepTrace(NamedTuple):
    """Per-step junction quantities (from ``record_steps=True``), each (n_cycles, steps).

    Step ``n`` of cycle ``c`` ends at the boundary ``n + 1`` of the cycle's window.
    **Fields:** ``inflow_mg`` (total mass entering during the step), ``inflow_fuel_mg``
    (its fuel-derived part), ``mass_mg`` and ``fuel_mass_mg`` (junction contents at the end
    of the step), ``afr_junction`` (outflow A/F at the end of the step), ``afr_at_sensor``
    (the junction A/F delayed to the sensor, at the end of the step), ``dt_s`` (shape
    (n_cycles,), the step duration).
    """

    inflow_mg: jax.Array
    inflow_fuel_mg: jax.Array
    mass_mg: jax.Array
    fuel_mass_mg: jax.Array
    afr_junction: jax.Array
    afr_at_sensor: jax.Array
    dt_s: jax.Array


class EngineTrace(NamedTuple):
    """Outputs per exhaust event, each shape (n_events,) (n_events = n_cycles * n_cyl).

    **Fields:** ``afr_cylinder``: true A/F of the exhausting cylinder's cycle;
    ``afr_junction``: junction outflow A/F at the sample instant; ``afr_sensor_clean``: the
    sensor's noise-free lag output; ``afr_sensor``: the reading (with noise, offset and
    drift); ``time_s``: sample times from the first sample [s]; ``steps``:
    :class:`StepTrace` or None.
    """

    afr_cylinder: jax.Array
    afr_junction: jax.Array
    afr_sensor_clean: jax.Array
    afr_sensor: jax.Array
    time_s: jax.Array
    steps: StepTrace | None


def make_cycle_inputs(params: EngineParams, ivo_duration_deg, fuel_mg, speed_rpm, *,
                      key: jax.Array, firing_order) -> CycleInputs:
    """Trapped air and delivered fuel per cycle and phase.

    Air: ``Kbar (1 + K_i) m_dot(d) (1 + s eps)`` (eqs. 8-9) with ``eps ~ N(0, 1)`` drawn
    from ``key`` per cycle and cylinder (drawn in float32, so float32 and float64 runs see
    the same draws) and ``s = charge_scatter_std``; fuel:
    ``fuel_mg (1 + injector_deviation_i)``.

    **Arguments:** ``ivo_duration_deg``, ``fuel_mg`` (commanded): shape (n_cycles, n_cyl),
    phase order; ``speed_rpm``: shape (n_cycles,); ``firing_order``: static cylinder numbers.

    **Returns:** :class:`CycleInputs`.
    """
    ivo = jnp.asarray(ivo_duration_deg)
    eps = jax.random.normal(key, ivo.shape, dtype=jnp.float32)  # same draws in any precision
    return cycle_air_fuel(params, ivo, fuel_mg, speed_rpm, eps, firing_order=firing_order)


def cycle_air_fuel(params: EngineParams, ivo_duration_deg, fuel_mg, speed_rpm, scatter, *,
                   firing_order) -> CycleInputs:
    """:func:`make_cycle_inputs` with the scatter draws given: ``scatter`` = ``eps``.

    **Arguments:** ``ivo_duration_deg``, ``fuel_mg``, ``scatter``: shape (..., n_cyl), phase
    order (``scatter`` standard normal, cast to the air's dtype); ``speed_rpm``: shape
    (...,); ``firing_order``: static cylinder numbers. Also for one cycle (shape (n_cyl,)
    and a scalar speed), as the closed loop uses it.

    **Returns:** :class:`CycleInputs` of the same leading shape.
    """
    cyl = FiringOrder.of(firing_order).cylinder_of_phase
    n_cyl = len(cyl)
    ivo = jnp.asarray(ivo_duration_deg)
    speed = jnp.asarray(speed_rpm)[..., None]
    air = _airflow.air_charge_mg(ivo, params.K[cyl], params.airflow_coeffs, speed,
                                 params.airflow_speed_rpm, n_cyl)
    eps = jnp.asarray(scatter).astype(air.dtype)
    air = air * (1.0 + params.charge_scatter_std * eps)
    fuel = jnp.asarray(fuel_mg, air.dtype) * (1.0 + params.injector_deviation[cyl])
    return CycleInputs(air, fuel, jnp.asarray(speed_rpm, air.dtype))


def pulse_tables(params: EngineParams, grid: EngineGrid, dtype):
    """Fraction of each phase's pulse entering the junction in each step of a window.

    **Returns:** shape (steps_per_cycle, len(_OFFSETS) * n_cyl): column ``o * n_cyl + p``
    is the pulse of phase ``p`` of the cycle ``_OFFSETS[o]`` away from the window's cycle.
    """
    n_cyl = grid.n_cyl
    ev_deg = 720.0 / n_cyl
    runner = params.runner_delay_deg[FiringOrder(grid.firing_order).cylinder_of_phase]  # phase order
    edges = grid.crank_step_deg * jnp.arange(grid.steps_per_cycle + 1, dtype=dtype)
    bdc = (720.0 * jnp.asarray(_OFFSETS, dtype)[:, None] + ev_deg * jnp.arange(n_cyl, dtype=dtype)
           - params.sample_phase_deg)  # (n_off, n_cyl), window-relative
    pos = (bdc + runner).reshape(-1)
    cdf = pulse_cdf(edges[:, None] - pos[None, :], params.pulse)
    return (cdf[1:] - cdf[:-1]).astype(dtype)


def _extend(x, before: int, after: int):
    """Repeat the first entry ``before`` times and the last ``after`` times (axis 0)."""
    return jnp.concatenate([jnp.repeat(x[:1], before, axis=0), x, jnp.repeat(x[-1:], after, axis=0)])


def _foh_coefficients(x):
    """Exact first-order-lag step for an input linear within the step, ``x = dt / T``.

    ``y1 = alpha y0 + b0 u0 + b1 u1``; ``b1 = 1 - (1 - alpha) / x`` by its series for
    small ``x`` (no cancellation), ``b0 = 1 - alpha - b1``.
    """
    alpha = jnp.exp(-x)
    one_minus = -jnp.expm1(-x)
    xs = jnp.minimum(x, 0.1)
    series = xs * (0.5 - xs * (1.0 / 6.0 - xs * (1.0 / 24.0 - xs * (1.0 / 120.0 - xs / 720.0))))
    b1 = jnp.where(x < 0.1, series, 1.0 - one_minus / jnp.maximum(x, 0.1))
    return alpha, one_minus - b1, b1


class EngineState(NamedTuple):
    """The engine's state between two cycle windows (a pytree; the carry of the cycle scan).

    **Fields:** ``mass_mg``, ``fuel_mass_mg``: the junction's total and fuel-derived
    contents [mg]; ``afr_sensor_clean``: the sensor's lag output at the window start (the
    next window's first sample) [A/F]; ``afr_at_sensor``: the delayed junction A/F at the
    window start [A/F]; ``history_afr``: shape (history_cycles * steps_per_cycle,), the
    junction A/F at the step boundaries of the last windows, oldest first;
    ``history_flow_dt_s``: shape (history_cycles,), those windows' step durations times
    their flow ratio (:func:`flow_ratio`): the reference flow's seconds per step [s].
    """

    mass_mg: jax.Array
    fuel_mass_mg: jax.Array
    afr_sensor_clean: jax.Array
    afr_at_sensor: jax.Array
    history_afr: jax.Array
    history_flow_dt_s: jax.Array


class WindowOutput(NamedTuple):
    """Samples of one cycle window, at its ``n_cyl`` event instants (phase order).

    **Fields:** ``afr_sensor_clean``, ``afr_junction``: shape (n_cyl,); ``steps``: with
    ``record_steps``, the tuple ``(inflow_mg, inflow_fuel_mg, mass_mg, fuel_mass_mg,
    afr_junction, afr_at_sensor)`` of shape-(steps_per_cycle,) arrays (see
    :class:`StepTrace`), else None.
    """

    afr_sensor_clean: jax.Array
    afr_junction: jax.Array
    steps: tuple | None


def engine_init(params: EngineParams, table, total_mg, fuel_mg, speed_rpm, *,
                grid: EngineGrid) -> EngineState:
    """The engine in (approximately) periodic steady state on one cycle's flows.

    The junction filled with the cycle's mean flow and composition, the history flat, then
    ``grid.warmup_cycles`` windows of :func:`engine_step` on that cycle repeated.

    **Arguments:** ``table``: :func:`pulse_tables` of ``params`` and ``grid``;
    ``total_mg``, ``fuel_mg``: shape (n_cyl,), exhaust mass (air + fuel) and fuel of each
    phase of that cycle [mg]; ``speed_rpm``: scalar; ``grid``: static.

    **Returns:** :class:`EngineState`, the state at the start of the first logged window.
    """
    H, N = grid.history_cycles, grid.steps_per_cycle
    r0 = flow_ratio(params, total_mg, speed_rpm)
    tau = params.junction_time_constant_s / r0
    cycle_s = 120.0 / speed_rpm
    M0 = tau * jnp.sum(total_mg) / cycle_s
    F0 = tau * jnp.sum(fuel_mg) / cycle_s
    L0 = (M0 - F0) / F0
    dtype = jnp.result_type(total_mg)
    dt0 = grid.crank_step_deg / (6.0 * speed_rpm)
    state = EngineState(M0, F0, L0, L0, jnp.full((H * N,), L0, dtype), jnp.full((H,), dt0 * r0, dtype))
    n_off = len(_OFFSETS)
    tot_w, fuel_w = jnp.tile(total_mg, n_off), jnp.tile(fuel_mg, n_off)
    warm = lambda _, st: engine_step(params, table, st, tot_w, fuel_w, dt0, grid=grid)[0]
    return jax.lax.fori_loop(0, grid.warmup_cycles, warm, state)


def engine_step(params: EngineParams, table, state: EngineState, total_mg, fuel_mg, dt_s, *,
                grid: EngineGrid, record_steps: bool = False) -> tuple[EngineState, WindowOutput]:
    """One 720 deg CA cycle window of the engine: junction, delay, sensor, samples.

    The window of cycle ``c`` starts at the first sample instant of the cycle; the pulses
    of cycles ``c-1, c, c+1`` reach into it, so it needs their inputs. The junction's
    residence time and the delay's flow follow cycle ``c``'s :func:`flow_ratio`.

    **Arguments:**
    - ``table``: :func:`pulse_tables` of ``params`` and ``grid``.
    - ``state``: :class:`EngineState` at the window start.
    - ``total_mg``, ``fuel_mg``: shape (len(_OFFSETS) * n_cyl,), exhaust mass and fuel of
      the phases of cycles ``c-1, c, c+1`` (in that order, each in phase order) [mg].
    - ``dt_s``: scalar, the duration of one crank-angle step in this window [s].
    - ``grid``, ``record_steps``: static, as :func:`simulate_engine`.

    **Returns:** ``(state at the window end, WindowOutput)``.
    """
    n_cyl, S, N = grid.n_cyl, grid.steps_per_event, grid.steps_per_cycle
    H = grid.history_cycles
    dtype = table.dtype
    dt = dt_s
    r = flow_ratio(params, total_mg[n_cyl:2 * n_cyl], grid.crank_step_deg / (6.0 * dt))
    tau = params.junction_time_constant_s / r
    T = params.sensor_time_constant_s
    D = params.sensor_delay_s  # in the reference flow's seconds
    steps_n = jnp.arange(1, N + 1, dtype=dtype)
    k_seg = jnp.arange(S - 1, -1, -1, dtype=dtype)  # powers S - i, i = 1..S
    M, F, y, u_prev, hist, du_hist = state
    du = dt * r  # the reference flow's seconds per step
    # 1. inflow per step, 2. the junction, exactly over each step.
    inflow = table @ jnp.stack([total_mg, fuel_mg], axis=1)  # (N, 2)
    a = jnp.exp(-dt / tau)
    g = -jnp.expm1(-dt / tau) * tau / dt

    def step(mf, m):
        mf = a * mf + g * m
        return mf, mf

    mf_end, mf = jax.lax.scan(step, jnp.stack([M, F]), inflow, unroll=grid.unroll)
    L = (mf[:, 0] - mf[:, 1]) / mf[:, 1]
    # 3. transport delay (plug flow): read the junction history where D seconds of the
    # reference flow have passed since (window-relative flow times, linear in each window).
    hist_all = jnp.concatenate([hist, L])  # (H + 1) N boundaries, oldest first
    dus = jnp.concatenate([du_hist, jnp.reshape(du, (1,))])  # (H + 1,), oldest first
    starts = N * du - jnp.flip(jnp.cumsum(jnp.flip(N * dus)))  # window starts; current at 0
    target = steps_n * du - D
    w = jnp.clip(jnp.sum(starts[None, :] < target[:, None], axis=1) - 1, 0, H)
    idx = w * N - 1 + (target - starts[w]) / dus[w]
    idx = jnp.clip(idx, 0.0, (H + 1) * N - 1.0)
    i0 = jnp.clip(jnp.floor(idx).astype(jnp.int32), 0, (H + 1) * N - 2)
    frac = idx - i0
    u = hist_all[i0] * (1.0 - frac) + hist_all[i0 + 1] * frac
    # 4. the sensor lag, exact per step, composed over each event's S steps.
    alpha, b0, b1 = _foh_coefficients(dt / T)
    v = b0 * jnp.concatenate([u_prev[None], u[:-1]]) + b1 * u
    seg = v.reshape(n_cyl, S) @ jnp.exp(-k_seg * (dt / T))
    alpha_S = jnp.exp(-S * dt / T)
    ys = [y]
    for q in range(n_cyl):
        ys.append(alpha_S * ys[-1] + seg[q])
    # 5. samples at the boundaries q S of the window.
    L_at = jnp.concatenate([hist[-1:], L[S - 1: N - 1: S]])
    steps = (inflow[:, 0], inflow[:, 1], mf[:, 0], mf[:, 1], L, u) if record_steps else None
    new_state = EngineState(mf_end[0], mf_end[1], ys[-1], u[-1], hist_all[N:], dus[1:])
    return new_state, WindowOutput(jnp.stack(ys[:-1]), L_at, steps)


def sensor_reading(params: EngineParams, afr_sensor_clean, time_s, noise):
    """The reading: lag output + offset + drift * time + ``noise_std`` * noise.

    **Arguments:** ``afr_sensor_clean``, ``time_s`` (from the first sample), ``noise``
    (standard normal, cast to the output's dtype): one shape. **Returns:** that shape.
    """
    noise = jnp.asarray(noise).astype(jnp.result_type(afr_sensor_clean))
    return (afr_sensor_clean + params.offset_afr + params.drift_afr_per_s * time_s
            + params.noise_std * noise)


def window_rows(x):
    """Per-cycle phase rows -> per-window rows of cycles ``c-1, c, c+1``.

    **Arguments:** ``x``: shape (n_cycles, n_cyl). The first cycle is repeated before the
    start and the last after the end. **Returns:** shape (n_cycles, len(_OFFSETS) * n_cyl).
    """
    x_ext = _extend(x, 1, 1)
    n_win = x_ext.shape[0] - 2
    return jnp.concatenate([x_ext[o + 1: o + 1 + n_win] for o in _OFFSETS], axis=1)


def simulate_engine(params: EngineParams, inputs: CycleInputs, *, key: jax.Array,
                    grid: EngineGrid = EngineGrid(), record_steps: bool = False) -> EngineTrace:
    """Simulate the reference engine over per-cycle inputs.

    :func:`engine_init` on the first cycle (with its ``grid.warmup_cycles`` windows), then a
    ``lax.scan`` of :func:`engine_step` over the cycles.

    **Arguments:**
    - ``params``: :class:`EngineParams` (its angles and delays within the bounds that
      :func:`afrjax.config.validate` checks).
    - ``inputs``: :class:`CycleInputs` (n_cycles >= 1).
    - ``key``: PRNG key of the sensor noise (keyword-only).
    - ``grid``: :class:`EngineGrid` (static); ``record_steps``: also return the per-step
      junction trace (static; memory grows with n_cycles * steps_per_cycle).

    **Returns:** :class:`EngineTrace`. Works under ``jit`` (with ``grid`` and
    ``record_steps`` static) and ``vmap`` over params, inputs and keys.
    """
    n_cyl, S, N = grid.n_cyl, grid.steps_per_event, grid.steps_per_cycle
    air, fuel, speed = inputs
    dtype = air.dtype
    total = air + fuel
    # Each window sees the pulses of cycles c-1, c, c+1.
    dt = grid.crank_step_deg / (6.0 * speed)
    table = pulse_tables(params, grid, dtype)  # (N, 3 n_cyl)
    state0 = engine_init(params, table, total[0], fuel[0], speed[0], grid=grid)

    def window(state, xs):
        tot_c, fuel_c, dt_c = xs
        return engine_step(params, table, state, tot_c, fuel_c, dt_c, grid=grid,
                           record_steps=record_steps)

    _, outs = jax.lax.scan(window, state0, (window_rows(total), window_rows(fuel), dt))
    sensor, junction = outs.afr_sensor_clean, outs.afr_junction
    afr_cyl = (air / fuel).reshape(-1)
    starts = jnp.concatenate([jnp.zeros(1, dtype), jnp.cumsum(N * dt)[:-1]])
    time_s = (starts[:, None] + S * dt[:, None] * jnp.arange(n_cyl, dtype=dtype)).reshape(-1)
    clean = sensor.reshape(-1)
    noise = jax.random.normal(key, clean.shape, dtype=jnp.float32)
    reading = sensor_reading(params, clean, time_s, noise)
    steps = StepTrace(*outs.steps, dt) if record_steps else None
    return EngineTrace(afr_cyl, junction.reshape(-1), clean, reading, time_s, steps)


class EngineCycleState(NamedTuple):
    """State of :class:`EngineCyclePlant`: ``engine`` (:class:`EngineState`), ``table``
    (:func:`pulse_tables`, fixed), ``time_s`` (of the next window's first sample)."""

    engine: EngineState
    table: jax.Array
    time_s: jax.Array


@dataclass(frozen=True)
class EngineCyclePlant:
    """The reference engine as a cycle plant (see :mod:`afrjax.plant.cycle_plant`); params:
    :class:`EngineParams`. Static and hashable (``grid``: :class:`EngineGrid`)."""

    grid: EngineGrid = EngineGrid()

    @property
    def firing_order(self) -> tuple[int, ...]:
        return self.grid.firing_order

    def charge(self, params: EngineParams, ivo_duration_deg, fuel_mg, speed_rpm, scatter):
        """Air and fuel of one cycle's phases, with the charge scatter ``scatter`` (phase order)."""
        cyc = cycle_air_fuel(params, ivo_duration_deg, fuel_mg, speed_rpm, scatter,
                             firing_order=self.grid.firing_order)
        return cyc.air_mg, cyc.fuel_mg

    def init(self, params: EngineParams, ivo_duration_deg, fuel_mg, speed_rpm, scatter) -> EngineCycleState:
        """:func:`engine_init` on one cycle's commands (phase order)."""
        air, fuel = self.charge(params, ivo_duration_deg, fuel_mg, speed_rpm, scatter)
        table = pulse_tables(params, self.grid, air.dtype)
        state = engine_init(params, table, air + fuel, fuel, speed_rpm, grid=self.grid)
        return EngineCycleState(state, table, jnp.zeros((), air.dtype))

    def step(self, params: EngineParams, state: EngineCycleState, air_mg, fuel_mg, speed_rpm, noise):
        """One window (:func:`engine_step`); ``air_mg``, ``fuel_mg``: shape (3, n_cyl), cycles
        ``c-1, c, c+1``; ``noise``: shape (n_cyl,). **Returns:** ``(state, readings (n_cyl,))``."""
        grid = self.grid
        dt = grid.crank_step_deg / (6.0 * speed_rpm)
        engine, out = engine_step(params, state.table, state.engine, (air_mg + fuel_mg).reshape(-1),
                                  fuel_mg.reshape(-1), dt, grid=grid)
        t = state.time_s
        time_s = t + grid.steps_per_event * dt * jnp.arange(grid.n_cyl, dtype=t.dtype)
        y = sensor_reading(params, out.afr_sensor_clean, time_s, noise)
        return EngineCycleState(engine, state.table, t + grid.steps_per_cycle * dt), y
