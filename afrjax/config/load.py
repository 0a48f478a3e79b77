"""Loading: schema defaults <- preset <- base <- ``key=value`` overrides, then validated."""
from __future__ import annotations

import hashlib
import pickle
import sys
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path

import omegaconf
import yaml
from omegaconf import DictConfig, OmegaConf, flag_override
from omegaconf.errors import OmegaConfBaseException

from ..errors import AfrjaxError
from .checks import validate
from .schema import PRESETS, Config

def _one_line(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()
    return text[0] if text else type(exc).__name__


def parse_overrides(overrides: Sequence[str]) -> tuple[str, list[str]]:
    """Split ``preset=NAME`` from the other ``key=value`` overrides and check their form."""
    preset = "paper"
    rest: list[str] = []
    for item in overrides:
        if "=" not in item or item.startswith("="):
            raise AfrjaxError(f"override {item!r} is not of the form key=value")
        key, value = item.split("=", 1)
        if "${" in value:
            raise AfrjaxError(f"bad override {item!r}: interpolations (${{...}}) are not allowed in overrides")
        if key == "preset":
            if value not in PRESETS:
                raise AfrjaxError(f"unknown preset {value!r}; known: {', '.join(PRESETS)}")
            preset = value
        else:
            rest.append(item)
    return preset, rest


_PRESET_PICKLES: dict[str, bytes] = {}


def _stored_preset(preset: str) -> Path | None:
    """Where a preset's pickled defaults are kept across processes: beside the compilation
    cache, keyed by afrjax's source, OmegaConf's version and Python's; None with the cache
    off (``AFRJAX_CACHE=0``). The folder is trusted as the compilation cache is."""
    from .._jax import cache_wanted, default_cache_dir, source_hash

    if not cache_wanted():
        return None
    key = hashlib.sha256(repr((source_hash(), omegaconf.__version__, sys.version)).encode()).hexdigest()
    return default_cache_dir() / "afrjax-config" / f"{preset}-{key[:32]}.pickle"


def _preset_pickle(preset: str) -> bytes:
    """The pickled defaults of ``preset`` (schema <- preset), built once per install: the
    structured schema takes about 0.25 s to build, the pickle a few ms to read."""
    from .._jax import put_cache_file

    path = _stored_preset(preset)
    if path is not None:
        try:
            blob = path.read_bytes()
            pickle.loads(blob)  # a damaged file is built again
            return blob
        except Exception:
            pass
    cfg = OmegaConf.merge(OmegaConf.structured(Config), PRESETS[preset])
    OmegaConf.resolve(cfg)
    blob = pickle.dumps(cfg)
    if path is not None:
        put_cache_file(path, blob)  # a read-only cache: built again next time
    return blob


def _preset_config(preset: str) -> DictConfig:
    """A new config: schema defaults <- preset. Built once per process and kept pickled
    (building the structured schema and deep-copying it were most of a ``load_config``;
    unpickling is several times faster), and across processes (:func:`_preset_pickle`)."""
    if preset not in _PRESET_PICKLES:
        _PRESET_PICKLES[preset] = _preset_pickle(preset)
    return pickle.loads(_PRESET_PICKLES[preset])


_OVERRIDE_ERRORS = (OmegaConfBaseException, yaml.YAMLError, ValueError, OverflowError)


def _merge_into(cfg: DictConfig, other) -> None:
    """``OmegaConf.merge(cfg, other)`` in place (no copy of ``cfg``): a read-only ``base``
    makes ``cfg`` read-only, as merge does, and later merges write through that as merge does."""
    with flag_override(cfg, "readonly", False):
        cfg.merge_with(other)


def _merge_overrides(fresh: Callable[[], DictConfig], dotlist: list[str]) -> DictConfig:
    """``fresh()`` <- each ``key=value`` in order, in one merge; where that fails, one at a
    time into a new ``fresh()``, so that the error names the first item that fails."""
    cfg = fresh()
    try:
        _merge_into(cfg, OmegaConf.from_dotlist(list(dotlist)))
        return cfg
    except _OVERRIDE_ERRORS:
        cfg = fresh()
    for item in dotlist:
        try:
            _merge_into(cfg, OmegaConf.from_dotlist([item]))
        except _OVERRIDE_ERRORS as exc:
            raise AfrjaxError(f"bad override {item!r}: {_one_line(exc)}") from None
    return cfg  # pragma: no cover (the merge of all failed, so one of them fails)


def load_config(overrides: Sequence[str] = (), base: Mapping | DictConfig | None = None
                ) -> DictConfig:
    """The validated config: schema defaults <- preset <- ``base`` <- ``overrides``.

    **Arguments:** ``overrides``: ``key=value`` strings (OmegaConf dotlist; lists as
    ``[1,2,3]``; ``preset=NAME`` picks a preset; no ``${...}`` interpolations);
    ``base``: an optional mapping merged before the overrides (e.g. a saved run config, or
    an experiment's own defaults).

    **Returns:** a read-only ``DictConfig`` of :class:`Config`.
    """
    preset, dotlist = parse_overrides(overrides)

    def fresh() -> DictConfig:
        cfg = _preset_config(preset)
        if base is not None:
            try:
                _merge_into(cfg, base)
            except OmegaConfBaseException as exc:
                raise AfrjaxError(f"bad config: {_one_line(exc)}") from None
        return cfg

    cfg = _merge_overrides(fresh, dotlist)
    if base is not None:  # the only source of interpolations (overrides refuse them)
        try:
            OmegaConf.resolve(cfg)
        except OmegaConfBaseException as exc:  # an interpolation in ``base``
            raise AfrjaxError(f"bad config: {_one_line(exc)}") from None
    validate(cfg)
    OmegaConf.set_readonly(cfg, True)
    return cfg


def to_yaml(cfg: DictConfig) -> str:
    return OmegaConf.to_yaml(cfg, resolve=True)


def to_container(cfg: DictConfig) -> dict:
    return OmegaConf.to_container(cfg, resolve=True)  # type: ignore[return-value]


class ConfigView:
    """A read-only config's values as plain Python, read from it once (:func:`config_view`).

    Attribute reads as on the config (``view.identify.n_seeds``); a section is a view of its
    own, a list a tuple, a scalar itself; ``items()`` and ``keys()`` as on a section. Each
    value is read from the config the first time it is asked for and kept: OmegaConf
    resolves a node on every read (about 10-20 us each; a later ``identify_log`` call read
    about a hundred).
    """

    __slots__ = ("_node", "_values")

    def __init__(self, node: DictConfig):
        self._node, self._values = node, {}

    def __getattr__(self, name: str):
        if name.startswith("__"):
            raise AttributeError(name)
        values = self._values
        try:
            return values[name]
        except KeyError:
            value = values[name] = _plain(getattr(self._node, name))
            return value

    __getitem__ = __getattr__

    def keys(self):
        return list(self._node.keys())

    def items(self):
        return [(k, getattr(self, k)) for k in self._node.keys()]

    def __contains__(self, name) -> bool:
        return name in self._node

    def __repr__(self) -> str:
        return f"ConfigView({self._node!r})"


def _plain(value):
    if isinstance(value, DictConfig):
        return ConfigView(value)
    if isinstance(value, omegaconf.ListConfig):
        return tuple(_plain(v) for v in value)
    return value


_VIEWS: dict[int, tuple[DictConfig, ConfigView]] = {}
_MAX_VIEWS = 16  # the configs of a notebook or an experiment's variants


def config_view(cfg):
    """:class:`ConfigView` of ``cfg``, one per config object: for code that reads the config
    on every call (the identification of one log after another with one config). A config
    that is not read-only (not from :func:`load_config`, or made writable) is read as it
    is, every time: it may change. A view passes through."""
    if not isinstance(cfg, DictConfig) or not OmegaConf.is_readonly(cfg):
        return cfg
    hit = _VIEWS.get(id(cfg))
    if hit is not None and hit[0] is cfg:
        return hit[1]
    if len(_VIEWS) >= _MAX_VIEWS:
        _VIEWS.pop(next(iter(_VIEWS)))
    view = ConfigView(cfg)
    _VIEWS[id(cfg)] = (cfg, view)  # the config is held: its id is not reused while kept
    return view
