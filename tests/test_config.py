"""Configs: the paper preset, overrides, and one-line errors for bad ones."""
import pytest
from omegaconf.errors import ReadonlyConfigError

from afrjax.config import load_config, to_yaml
from afrjax.errors import AfrjaxError


def test_paper_preset_defaults():
    cfg = load_config(["preset=paper"])
    assert cfg.engine.speed_rpm == 1600 and cfg.engine.n_cyl == 4
    assert list(cfg.engine.firing_order) == [1, 3, 4, 2]
    assert list(cfg.engine.airflow_coeffs) == [-0.0000209, 0.00444, 0.31, 7.0848]
    assert (cfg.engine.displacement_l, cfg.engine.bore_mm, cfg.engine.stroke_mm) == (1.8, 80.0, 89.0)
    assert sum(cfg.mixing.c) == pytest.approx(1.0)
    # the paper's Table 2 DE taps are the preset's true mixing
    assert list(cfg.mixing.c) == [0.516, 0.278, 0.132, 0.074]


def test_overrides_reach_the_config():
    cfg = load_config(["plant=event", "scenario=ivct-steps", "seed=7", "engine.speed_rpm=2000",
                       "engine.firing_order=[1,2,4,3]", "engine.K=[0.01,0,0,-0.01]",
                       "mixing.c=[0.6,0.4]", "sensor.time_constant_s=0.08", "sensor.delay_events=1.5",
                       "sensor.discretisation=tustin", "sensor.noise_std=0"])
    assert cfg.scenario == "ivct-steps" and cfg.seed == 7 and cfg.engine.speed_rpm == 2000.0
    assert list(cfg.engine.firing_order) == [1, 2, 4, 3] and list(cfg.mixing.c) == [0.6, 0.4]
    assert cfg.sensor.discretisation == "tustin" and cfg.sensor.noise_std == 0.0
    assert "time_constant_s: 0.08" in to_yaml(cfg)


@pytest.mark.parametrize("override, pattern", [
    ("sensor.foo=1", r"Key 'foo' not in 'SensorConfig'"),
    ("nosuchsection.x=1", r"Key 'nosuchsection'"),
    ("sensor.time_constant_s=fast", r"could not be converted to Float"),
    ("seed=1.5", r"seed"),
    ("engine.K=abc", r"engine.K|ListConfig"),
    ("sensor.time_constant_s=-0.1", r"sensor.time_constant_s must be positive"),
    ("sensor.delay_events=40", r"sensor.delay_events must lie in"),
    ("sensor.discretisation=euler", r"sensor.discretisation must be"),
    ("mixing.c=[0.5,0.6]", r"mixing.c must sum to 1"),
    ("engine.K=[0.1,0.1]", r"engine.K must have 4 entries"),
    ("engine.firing_order=[1,1,2,3]", r"engine.firing_order must be a permutation"),
    ("plant=gtpower", r"plant must be one of"),
    ("scenario=drive", r"scenario must be one of"),
    ("engine.speed_rpm=0", r"engine.speed_rpm must be positive"),
    ("scenarios.identification.ivo_max_deg=300", r"outside the air-flow fit's range"),
    ("preset=nope", r"unknown preset"),
    ("justakey", r"not of the form key=value"),
    ("engine.K=[0.1,0.2", r"bad override 'engine.K=\[0.1,0.2'"),
])
def test_bad_override_is_a_one_line_error(override, pattern):
    with pytest.raises(AfrjaxError, match=pattern) as info:
        load_config([override])
    assert "\n" not in str(info.value)


def test_config_is_read_only():
    cfg = load_config([])
    with pytest.raises(ReadonlyConfigError):
        cfg.seed = 3
    with pytest.raises(ReadonlyConfigError):
        cfg.sensor.time_constant_s = 0.1
    assert cfg.seed == load_config([]).seed


def test_the_presets_defaults_are_kept_across_processes(tmp_path, monkeypatch):
    """The schema's defaults are built once per install and read back: the same config as
    built from the schema, a damaged file built again, nothing kept with the cache off."""
    from omegaconf import OmegaConf

    from afrjax.config import load as load_mod
    from afrjax.config.schema import PRESETS, Config

    monkeypatch.setenv("AFRJAX_CACHE_DIR", str(tmp_path))
    monkeypatch.setattr(load_mod, "_PRESET_PICKLES", {})  # as a new process
    built = OmegaConf.merge(OmegaConf.structured(Config), PRESETS["paper"])
    first = load_config(["seed=4"])
    (path,) = (tmp_path / "afrjax-config").glob("paper-*.pickle")
    monkeypatch.setattr(load_mod, "_PRESET_PICKLES", {})
    again = load_config(["seed=4"])
    assert OmegaConf.to_container(again) == OmegaConf.to_container(first)
    assert OmegaConf.to_container(load_config([])) == OmegaConf.to_container(built)
    path.write_bytes(b"not a pickle")
    monkeypatch.setattr(load_mod, "_PRESET_PICKLES", {})
    assert OmegaConf.to_container(load_config([])) == OmegaConf.to_container(built)
    assert load_mod._preset_pickle("paper") == path.read_bytes()  # replaced by a good one
    monkeypatch.setenv("AFRJAX_CACHE", "0")
    assert load_mod._stored_preset("paper") is None


def test_config_view_reads_every_value_as_the_config_has_it_once_per_config():
    """:func:`config_view`: every leaf of the config as its plain value (lists as tuples,
    sections as views, ``items`` in order), one view per read-only config object, and a
    config that may change read as it is."""
    from omegaconf import DictConfig, ListConfig, OmegaConf

    from afrjax.config import ConfigView, config_view

    cfg = load_config(["identify.n_seeds=3", "engine.speed_rpm=2400"])
    view = config_view(cfg)
    assert isinstance(view, ConfigView) and config_view(cfg) is view and config_view(view) is view
    assert config_view(load_config([])) is not view  # another config object, its own view

    def as_tuples(x):  # nested lists as nested tuples
        return tuple(as_tuples(y) for y in x) if isinstance(x, list) else x

    def walk(node, v, path):
        assert v.keys() == list(node.keys()), path
        for (k, value), (k2, got) in zip(node.items(), v.items()):
            assert k == k2 and (got is getattr(v, k)), (path, k)
            if isinstance(value, DictConfig):
                walk(value, got, f"{path}.{k}")
            elif isinstance(value, ListConfig):
                assert got == as_tuples(OmegaConf.to_container(value)), (path, k)
            else:
                assert got == value and type(got) is type(value), (path, k)

    walk(cfg, view, "cfg")
    assert view.identify.n_seeds == 3 and view.engine.speed_rpm == 2400.0 and "identify" in view
    mutable = OmegaConf.create(OmegaConf.to_container(cfg))  # not read-only: it may change
    assert config_view(mutable) is mutable and config_view(mutable).seed == cfg.seed
    mutable.seed = 7
    assert config_view(mutable).seed == 7
