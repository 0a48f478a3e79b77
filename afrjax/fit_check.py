"""Whether a model describes its data at all: the identified fit of the steady sets against
that of no cylinder differences (every phase of a set at the set's mean reading,
:func:`afrjax.identify.datasets.no_pattern_fitness`).

``identify`` warns with it (:func:`pattern_fit_warning`) and every
``estimate`` repeats it from the params file's ``fitness`` and ``fitness_no_pattern``
(:func:`afrjax.observer.estimate.warn_params_fit`); a module of its own, so that
``estimate`` does not import the identification.
"""
from __future__ import annotations

import math

#: the test fails where the model's fitness is more than this many times that of no
#: cylinder differences at all ... (OpenWAM's engine, 2026-12-24: its own bench cubic 1.09,
#: the estimate 2.5 % off; the cubic 2 % of the way to the paper's 1.19, 2.7 %; 5 % of the
#: way 1.41, 6.5 %, worse than the trivial estimator's 3.7 %; 10 % 1.85, 20 %; the paper's
#: 14.7, 30 %. The reference engine's default grid: at most 0.83 (seed 0; 1.00 on the charge
#: path) and 0.88 (seed 2))
PATTERN_FIT_RATIO = 1.3
#: ... and worse than it by more than this fraction of the mean A/F (in RMSE): a model
#: that misses a tiny pattern (a balanced engine, no noise) by a tiny amount is not wrong
PATTERN_FIT_MIN_EXCESS = 0.001


def pattern_fit_fails(fitness, fitness_no_pattern, mean_afr) -> bool:
    """Whether ``fitness`` (eq. 17, ``100 * RMSE``) is more than :data:`PATTERN_FIT_RATIO`
    times ``fitness_no_pattern`` and above it by more than :data:`PATTERN_FIT_MIN_EXCESS` of
    the mean A/F ``mean_afr`` [A/F]. ``None`` or non-finite values (a file from before):
    ``False``."""
    try:
        f, f0, level = float(fitness), float(fitness_no_pattern), float(mean_afr)
    except (TypeError, ValueError):
        return False
    if not (math.isfinite(f) and math.isfinite(f0) and math.isfinite(level)):
        return False
    return f > PATTERN_FIT_RATIO * f0 and (f - f0) / 100.0 > PATTERN_FIT_MIN_EXCESS * abs(level)


def pattern_fit_warning(fitness: float, fitness_no_pattern: float, mean_afr: float, check: str) -> str | None:
    """A warning where the identified model fits the steady sets far worse than no cylinder
    differences at all (each set's mean sensor reading at every phase,
    :func:`~afrjax.identify.datasets.no_pattern_fitness`): by more than
    :data:`PATTERN_FIT_RATIO` times and by more than :data:`PATTERN_FIT_MIN_EXCESS` of the
    mean A/F ``mean_afr`` (:func:`pattern_fit_fails`). The model's level and pattern then come
    from something it does not describe (an air-flow cubic of another engine, a wrong fuel
    column, a sensor offset), and the estimates with its parameters are far off (OpenWAM's
    logs with the paper's cubic: fitness 60.6 against 4.1, the estimate 30 % off).
    ``check``: what to check, for the message. **Returns:** the one-line warning, or
    ``None``."""
    if not pattern_fit_fails(fitness, fitness_no_pattern, mean_afr):
        return None
    return (f"the identified model fits the steady sets {fitness / fitness_no_pattern:.1f} times worse than no "
            f"cylinder differences at all (fitness {fitness:.3g} against {fitness_no_pattern:.3g} for each set's "
            f"mean sensor reading at every phase): it does not describe this engine, and estimates with these "
            f"parameters are not to be trusted; check {check}")
