"""The table walk: every field's :class:`~afrjax.config.schema.Rule`, checked by one loop,
and the one-line message that names the key."""
from __future__ import annotations

import math
import typing
from dataclasses import fields, is_dataclass
from typing import Any, Union

from omegaconf import OmegaConf

from ..errors import AfrjaxError
from .schema import INT_RANGE, Config, Rule, defaults

def _err(key: str, msg: str) -> AfrjaxError:
    return AfrjaxError(f"bad config: {key} {msg}")


def _fmt(x) -> str:
    return f"{x:g}" if isinstance(x, float) else str(x)


def _rules(cls: type, prefix: str = ""):
    """``(key, leaf type, Rule or None)`` for every leaf of the schema under ``cls``."""
    hints = typing.get_type_hints(cls)
    for f in fields(cls):
        tp = hints[f.name]
        if is_dataclass(tp):
            yield from _rules(tp, f"{prefix}{f.name}.")
        else:
            yield f"{prefix}{f.name}", tp, f.metadata.get("rule")


def _scalar_type(tp) -> type:
    """``int``/``float``/``str``/``bool`` under Optional[...] and list[...] (nested)."""
    while typing.get_origin(tp) in (list, Union):
        tp = next(a for a in typing.get_args(tp) if a is not type(None))
    return tp


#: every leaf of the schema: key -> (scalar type, its Rule or None)
RULES = {key: (_scalar_type(tp), rule) for key, tp, rule in _rules(Config)}


def get_key(cfg, key: str):
    node = cfg
    for part in key.split("."):
        node = node[part]
    return node


def bound_value(b, cfg) -> tuple[float, str]:
    """A bound's value and how the message names it."""
    if isinstance(b, str):
        v = get_key(cfg, b) if cfg is not None else _get_default(b)
        return v, f"{b}={_fmt(v)}"
    return b, _fmt(b)


def _get_default(key: str):
    cls: Any = Config
    parts = key.split(".")
    for part in parts[:-1]:
        cls = typing.get_type_hints(cls)[part]
    return defaults(cls)[parts[-1]]


def _range_text(rule: Rule, cfg) -> tuple[str, Any, Any]:
    lo = rule.gt if rule.gt is not None else rule.ge
    hi = rule.lt if rule.lt is not None else rule.le
    lo_v, lo_s = bound_value(lo, cfg) if lo is not None else (None, "")
    hi_v, hi_s = bound_value(hi, cfg) if hi is not None else (None, "")
    if lo is not None and hi is not None:
        text = (f"must lie in {'(' if rule.gt is not None else '['}{lo_s}, {hi_s}"
                f"{')' if rule.lt is not None else ']'}")
    elif lo is not None:
        if lo_v == 0:
            text = "must be positive" if rule.gt is not None else "must be non-negative"
        else:
            text = f"must be above {lo_s}" if rule.gt is not None else f"must be at least {lo_s}"
    else:
        text = f"must be below {hi_s}" if rule.lt is not None else f"must be at most {hi_s}"
    return text, lo_v, hi_v


def check_value(key: str, value, cfg=None, *, check_length: bool = True) -> str | None:
    """The problem with ``value`` for the config key ``key`` by its table entry (``None``:
    fine). Bounds that name another key read it from ``cfg`` (default: the schema's
    defaults). Used by :func:`validate` and for values from elsewhere (parameter files,
    whose lists' length ``check_length=False`` leaves to the caller)."""
    tp, rule = RULES[key]
    rule = rule or Rule()
    note = f" ({rule.note})" if rule.note else ""
    if value is None:
        return None if rule.null or tp is str else f"must not be null{note}"
    if isinstance(value, (list, tuple)) or OmegaConf.is_list(value):
        values = list(value)
        if rule.nonempty and not values:
            return f"must not be empty{note}"
        if rule.length is not None and check_length:
            n, n_s = bound_value(rule.length, cfg)
            if len(values) != n:
                what = f" ({rule.length})" if isinstance(rule.length, str) else f" ({rule.note})" if rule.note else ""
                return f"must have {n} entries{what}, got {len(values)}"
        flat = []
        for v in values:
            flat.extend(list(v) if isinstance(v, (list, tuple)) or OmegaConf.is_list(v) else [v])
        for v in flat:
            msg = _check_scalar(tp, rule, v, cfg, note)
            if msg:
                return f"entries {msg}" if "must be finite" not in msg else msg
        return None
    return _check_scalar(tp, rule, value, cfg, note)


def _check_scalar(tp, rule: Rule, v, cfg, note: str) -> str | None:
    if tp is str:
        if rule.choices is not None and v not in rule.choices:
            return f"must be one of {', '.join(rule.choices)}, got {v!r}"
        return None
    if tp is bool or isinstance(v, bool):
        return None
    if tp is int and not INT_RANGE[0] <= v <= INT_RANGE[1]:
        return f"must lie in [{INT_RANGE[0]}, {INT_RANGE[1]}], got {v}"
    if not math.isfinite(v):
        return f"must be finite, got {v}"
    if all(b is None for b in (rule.gt, rule.ge, rule.lt, rule.le)):
        return None
    text, lo, hi = _range_text(rule, cfg)
    ok = ((rule.gt is None or v > lo) and (rule.ge is None or v >= lo)
          and (rule.lt is None or v < hi) and (rule.le is None or v <= hi))
    if ok:
        return None
    null = " (or null)" if rule.null else ""
    return f"{text}{note}{null}, got {_fmt(v)}"


def _check_table(cfg) -> None:
    for key in RULES:
        msg = check_value(key, get_key(cfg, key), cfg)
        if msg:
            raise _err(key, msg)

