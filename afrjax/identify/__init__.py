"""Identification of the event model from sensor data (paper section 3.2 and beyond).

- :mod:`.space` -- the box-bounded search vector <-> event-model parameters (sum c = 1);
- :mod:`.datasets` -- steady-set statistics and transient logs as pytrees;
- :mod:`.objective` -- eq. 17 (``100 * RMSE``) as residuals: closed-form steady state or
  simulation; a hook for further objectives;
- :mod:`.sampler` -- the fast DE sampler (evosax's DE with an O(P) ``ask``);
- :mod:`.evolution` -- DE through evosax, vmapped over population, seeds and data sets;
- :mod:`.search` -- the one driver: DE from several seeds, polish, best seed, spread;
- :mod:`.sharding` -- the batch axis over all devices;
- :mod:`.polish` -- Levenberg-Marquardt from the DE best;
- :mod:`.identifiability` -- ``J^T J``: rank, condition number, standard errors, warnings;
- :mod:`.pipeline` -- the event model as a search problem; :func:`identify` /
  :func:`identify_many` for event logs;
- :mod:`.sensor_step` -- the sensor's lag and delay from a step log, as a search problem;
- :mod:`.rls` -- the paper's RLS baseline: per-phase taps from known cylinder A/F;
- :mod:`.results` -- results as PARAMS.json content (design section 6).

The library takes typed settings (:class:`IdentifySettings`, :class:`Space`); reading them
from a config is :mod:`afrjax.workflows.identify`.
"""
from .datasets import DataInfo, SteadyData, TransientData, stack_data, steady_data, transient_data
from .evolution import (DEHyper, DEResult, DESettings, batch_keys, clip_unit, finite_or_inf, repeat_data,
                        run_de)
from .identifiability import (Identifiability, analyse, describe_combination, fisher_analysis,
                              jacobian_batch, seed_disagreement, sum_zero_basis)
from .objective import (OBJECTIVES, Objective, ObjectiveSpec, fitness, fitness_from_residuals,
                        get_objective, register_objective, residuals, unit_fitness, unit_residuals)
from .pipeline import IdentifyResult, IdentifySettings, identify, identify_data, identify_many, prepare, prepare_many
from .polish import PolishResult, levenberg_marquardt, polish_batch
from .rls import RLSResult, identify_c_phase, phase_regressors, rls, rls_final_state, rls_regression, sensor_filter
from .search import Problem, SearchResult, search, seed_spread
from .sensor_step import SensorStepResult, StepData, identify_sensor_step, step_data, step_residuals
from .sharding import batch_mesh, pad_batch, shard_batch, sharded_call
from .space import Space, SpaceLayout, from_params, make_space, natural_vector, to_params

__all__ = [
    "DataInfo", "SteadyData", "TransientData", "stack_data", "steady_data", "transient_data",
    "DEHyper", "DEResult", "DESettings", "batch_keys", "clip_unit", "finite_or_inf", "repeat_data", "run_de",
    "Identifiability", "analyse", "describe_combination", "fisher_analysis", "jacobian_batch",
    "seed_disagreement", "sum_zero_basis",
    "OBJECTIVES", "Objective", "ObjectiveSpec", "fitness", "fitness_from_residuals",
    "get_objective", "register_objective", "residuals", "unit_fitness", "unit_residuals",
    "IdentifyResult", "IdentifySettings", "identify", "identify_data", "identify_many", "prepare", "prepare_many",
    "PolishResult", "levenberg_marquardt", "polish_batch",
    "RLSResult", "identify_c_phase", "phase_regressors", "rls", "rls_final_state", "rls_regression", "sensor_filter",
    "Problem", "SearchResult", "search", "seed_spread",
    "SensorStepResult", "StepData", "identify_sensor_step", "step_data", "step_residuals",
    "batch_mesh", "pad_batch", "shard_batch", "sharded_call",
    "Space", "SpaceLayout", "from_params", "make_space", "natural_vector", "to_params",
]
