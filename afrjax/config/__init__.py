"""Structured configs with ``key=value`` overrides (OmegaConf).

:func:`load_config` merges a preset and dotlist overrides into the schema, so an unknown key
or a value of the wrong type is rejected, and :func:`validate` checks ranges and
consistency. Every failure is an :class:`~afrjax.errors.AfrjaxError` with a one-line message
naming the key. Interpolations (``${...}``) are refused in overrides: an override is a value.

One module per idea:

- :mod:`~afrjax.config.schema`: the tree of dataclasses; a field's range sits next to its
  definition (``_f(default, gt=0)``: a :class:`Rule` in the field's metadata);
- :mod:`~afrjax.config.rules`: the table walk that checks every field by its Rule;
- :mod:`~afrjax.config.operating_point`: what the scenarios' nulls mean (durations around
  ``engine.ivo_base_deg``, the sensor delay in seconds, a scenario's length);
- :mod:`~afrjax.config.checks`: what ties several fields together, and memory;
- :mod:`~afrjax.config.load`: presets, overrides, merging.

The default (preset ``paper``) is the engine of the paper: Table 1, eq. 8, 1600 rpm.
"""
from .checks import check_memory, memory_needs, physical_memory_bytes, validate
from .load import ConfigView, config_view, load_config, parse_overrides, to_container, to_yaml
from .operating_point import (control_ivo_deg, grid_point_cycles, identification_range_deg,
                              identification_set_cycles, ivct_steps_deg,
                              scenario_duration_s, sensor_delay_s, sensor_step_ivo_deg, speed_ramp_step_cycles,
                              speed_sweep_ivo_deg)
from .rules import RULES, bound_value, check_value, get_key
from .schema import (IDENTIFY_OBJECTIVES, IDENTIFY_SAMPLERS, IDENTIFY_STRATEGIES, IDENTIFY_VARIANTS, INT_RANGE,
                     PLANTS, PRECISIONS, PRESETS, SCENARIOS, ChannelMapConfig, Config, ControlConfig,
                     DiagnosisConfig, DriveCycleScenario, EngineConfig, ExperimentConfig, IdentificationScenario,
                     IdentifyConfig, IvctStepsScenario, MixingConfig, ObserverConfig, OperatingGridScenario,
                     ReferenceEngineConfig, Rule, ScenariosConfig, SensorConfig, SensorStepScenario,
                     SpeedRampScenario, SpeedSweepScenario, defaults)

__all__ = [
    "load_config", "config_view", "ConfigView", "parse_overrides", "to_container", "to_yaml", "validate", "check_memory", "memory_needs",
    "physical_memory_bytes", "check_value", "bound_value", "get_key", "RULES", "defaults", "Rule", "Config",
    "PRESETS", "PLANTS", "SCENARIOS", "PRECISIONS", "IDENTIFY_OBJECTIVES", "IDENTIFY_STRATEGIES",
    "IDENTIFY_VARIANTS", "IDENTIFY_SAMPLERS", "INT_RANGE", "EngineConfig", "MixingConfig", "SensorConfig",
    "IdentificationScenario", "IvctStepsScenario", "SensorStepScenario", "SpeedSweepScenario",
    "SpeedRampScenario", "DriveCycleScenario", "OperatingGridScenario", "ScenariosConfig",
    "ReferenceEngineConfig", "ObserverConfig", "IdentifyConfig", "ChannelMapConfig", "ExperimentConfig",
    "DiagnosisConfig", "ControlConfig", "identification_range_deg", "identification_set_cycles", "ivct_steps_deg", "sensor_step_ivo_deg",
    "speed_sweep_ivo_deg", "control_ivo_deg", "speed_ramp_step_cycles", "sensor_delay_s", "scenario_duration_s",
    "grid_point_cycles",
]
