"""afrjax: individual-cylinder A/F estimation from one wide-band lambda sensor, in JAX.

The public surface at a glance (imported lazily: ``import afrjax`` stays light, and a name
loads its subpackage on first use):

- plant: :class:`EventModelParams`, :class:`EventInputs`, :func:`make_params`,
  :func:`simulate`, :func:`periodic_steady_state`; the reference engine
  :func:`simulate_engine`, :func:`effective_taps`;
- data: :class:`EventLog`, :func:`read_event_log`, :func:`write_event_log`,
  :func:`load_log`, :func:`import_measurement`, :func:`simulate_log`;
- config: :func:`load_config`;
- observers: :func:`make_observer_model`, :func:`kalman_filter`, :func:`estimate_log`,
  :func:`estimation_errors`, :func:`check_observability`;
- identification: :func:`identify_many`, :func:`identify_sensor_step`,
  :func:`identify_c_phase`, :func:`run_de` (typed settings); :func:`identify_log` (from a
  config, :mod:`afrjax.workflows.identify`); ``afrjax.identify`` is the subpackage;
- control: :func:`~afrjax.workflows.models.balance_problem_from_config`, :func:`run_balance`, :func:`closed_loop`;
- parameters files: :class:`IdentifiedParams`, :func:`read_params`, :func:`write_params`;
- errors: :class:`AfrjaxError`, :class:`AfrjaxWarning`;
- JAX set-up: :func:`enable_compilation_cache` (``import afrjax`` turns JAX's persistent
  compilation cache on already; ``AFRJAX_CACHE=0`` in the environment turns that off,
  ``AFRJAX_CACHE_DIR`` moves it: :mod:`afrjax._jax`).

Subpackages: :mod:`afrjax.plant`, :mod:`afrjax.data`, :mod:`afrjax.observer`,
:mod:`afrjax.identify`, :mod:`afrjax.control`, :mod:`afrjax.report`; the config-reading
flows above them: :mod:`afrjax.workflows`.
"""
from __future__ import annotations

import importlib

from ._jax import use_default_cache as _use_default_cache

__version__ = "0.1.0"

_use_default_cache()  # compiled programs survive the process (AFRJAX_CACHE=0: not)

_LAZY = {
    "EventModelParams": "afrjax.plant.event_model", "EventInputs": "afrjax.plant.event_model",
    "EventTrace": "afrjax.plant.event_model", "make_params": "afrjax.plant.event_model",
    "simulate": "afrjax.plant.event_model", "periodic_steady_state": "afrjax.plant.event_model",
    "simulate_engine": "afrjax.plant.engine_model", "effective_taps": "afrjax.plant.effective_taps",
    "EventLog": "afrjax.data.eventlog", "read_event_log": "afrjax.data.eventlog",
    "write_event_log": "afrjax.data.eventlog", "load_log": "afrjax.data.load",
    "import_measurement": "afrjax.data.measurement", "simulate_log": "afrjax.workflows.scenarios",
    "load_config": "afrjax.config",
    "make_observer_model": "afrjax.observer", "kalman_filter": "afrjax.observer",
    "estimate_log": "afrjax.observer", "estimation_errors": "afrjax.observer",
    "check_observability": "afrjax.observer",
    "identify_many": "afrjax.identify",
    "identify_log": "afrjax.workflows.identify", "identify_sensor_step": "afrjax.identify",
    "identify_c_phase": "afrjax.identify", "run_de": "afrjax.identify",
    "balance_problem_from_config": "afrjax.workflows.models", "run_balance": "afrjax.control", "closed_loop": "afrjax.control",
    "IdentifiedParams": "afrjax.paramsfile", "read_params": "afrjax.paramsfile",
    "write_params": "afrjax.paramsfile",
    "AfrjaxError": "afrjax.errors", "AfrjaxWarning": "afrjax.errors",
    "enable_compilation_cache": "afrjax._jax",
}

__all__ = sorted(_LAZY)


def __getattr__(name: str):
    if name in _LAZY:
        value = getattr(importlib.import_module(_LAZY[name]), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'afrjax' has no attribute {name!r}")


def __dir__():
    return sorted(set(globals()) | set(_LAZY))
