"""Kalman observers of the cylinders' A/F (design section 3; paper eqs. 13-16 and beyond).

- :mod:`.models` -- the state-space models ``"paper"``, ``"augmented"`` (default) and
  ``"periodic"`` built from event-model parameters.
- :mod:`.kalman` -- the filter over events (``lax.scan``, Joseph form, NaN skipping,
  chi-square gating): one step shared by the scan, the batch path and :func:`filter_step`;
  its negative log-likelihood.
- :mod:`.steady_state` -- steady-state gains (Riccati doubling) and the fixed-gain filter.
- :mod:`.known_inputs` -- the observer told what the commands did (closed loops).
- :mod:`.observability` -- rank of the observability matrix and the hidden patterns.
- :mod:`.estimate` -- estimates in cylinder numbers, a log's estimate, and the scores.
"""
from .estimate import (ErrorSummary, Estimate, ObserverSettings, constant_segments, cylinder_estimates,
                       estimate_log, estimation_errors, observer_kind, settling_cycles, steady_state_mask,
                       trivial_estimation_errors, true_cylinder_afr, window_mean_estimate)
from ._batched import symmetrize
from .kalman import (FilterInit, FilterResult, PredictionErrors, StepResult, filter_step,
                     initial_state, kalman_filter, kalman_filter_batch, negative_log_likelihood,
                     prediction_errors)
from .models import (MODELS, ObserverModel, cyclic_shift, fold_taps, make_observer_model,
                     model_period_s, n_cyl_of, phase_index)
from .observability import ObservabilityReport, check_observability, observability_matrix
from .steady_state import SteadyStateGains, steady_state_filter, steady_state_gains

__all__ = [
    "MODELS", "ErrorSummary", "Estimate", "ObserverSettings", "FilterInit", "FilterResult", "ObservabilityReport",
    "ObserverModel", "PredictionErrors", "StepResult", "SteadyStateGains", "check_observability",
    "constant_segments", "cyclic_shift", "cylinder_estimates", "estimate_log",
    "estimation_errors", "filter_step", "observer_kind", "fold_taps", "initial_state", "kalman_filter", "kalman_filter_batch", "make_observer_model",
    "model_period_s", "n_cyl_of", "negative_log_likelihood", "observability_matrix",
    "phase_index", "prediction_errors", "settling_cycles", "steady_state_filter",
    "steady_state_gains", "steady_state_mask", "symmetrize", "trivial_estimation_errors",
    "true_cylinder_afr", "window_mean_estimate",
]
