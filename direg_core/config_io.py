"""Configs in and out: YAML files and presets, plain dicts, ``--set key=value`` overrides.

``load_config`` is the one way to a validated ``DiregConfig`` (the defaults in ``config.py``, a
file or preset, then overrides); ``to_yaml`` writes one back so that ``load_config`` of the text
gives it again. Unknown or retired keys and wrongly typed values are ``ConfigError``s naming the
key path.
"""

from __future__ import annotations

import copy
import dataclasses
import types
import typing
from pathlib import Path
from typing import Any, Literal

import yaml

from direg_core.config import DiregConfig
from direg_core.config_checks import validate
from direg_core.errors import ConfigError


def _convert(tp: Any, value: Any, path: str) -> Any:
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if dataclasses.is_dataclass(tp):
        if not isinstance(value, dict):
            raise ConfigError(f"{path}: expected a mapping, got {value!r}")
        return from_dict(typing.cast(type, tp), value, path)
    if origin is Literal:
        if value not in args:
            raise ConfigError(f"{path}: {value!r} is not one of {list(args)}")
        return value
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        last: ConfigError | None = None
        for a in args:
            if a is type(None):
                continue
            try:
                return _convert(a, value, path)
            except ConfigError as e:
                last = e
        raise last or ConfigError(f"{path}: invalid value {value!r}")
    if origin in (list, tuple):
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{path}: expected a list, got {value!r}")
        inner = args[0] if args else Any
        return [_convert(inner, v, f"{path}[{i}]") for i, v in enumerate(value)]
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{path}: expected a number, got {value!r}")
        return float(value)
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{path}: expected an integer, got {value!r}")
        return value
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{path}: expected true/false, got {value!r}")
        return value
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{path}: expected a string, got {value!r}")
        return value
    return value


# Keys an older direg had, with what replaced them: a checkpoint keeps its whole config, so
# ``without_retired`` lets an older one load; a user who sets one is told its replacement.
RETIRED_KEYS = {
    "align.gnss_sigma_m": "align.gnss_bias_m and align.gnss_walk_m",
    "align.gnss_sigma_deg": "align.gnss_bias_deg and align.gnss_walk_deg",
    "align.gnss_correlation_s": "align.gnss_tau_s and align.gnss_heading_tau_s",
}


def without_retired(data: dict[str, Any]) -> dict[str, Any]:
    """``data`` (a config mapping) without the ``RETIRED_KEYS`` it holds."""
    out = copy.deepcopy(data)
    for key in RETIRED_KEYS:
        *parents, leaf = key.split(".")
        node: Any = out
        for p in parents:
            node = node.get(p) if isinstance(node, dict) else None
        if isinstance(node, dict):
            node.pop(leaf, None)
    return out


def from_dict(cls: type, data: dict[str, Any], path: str = "") -> Any:
    """Build dataclass ``cls`` from a (partial) mapping; unknown keys are errors."""
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = set(data) - names
    if unknown:
        where = f"{path}." if path else ""
        full = sorted(where + k for k in unknown)
        replaced = [f"{k} was replaced by {RETIRED_KEYS[k]}" for k in full if k in RETIRED_KEYS]
        raise ConfigError(
            f"unknown config key(s) {full}; "
            + (f"{'; '.join(replaced)}; " if replaced else "")
            + f"valid keys{' of ' + path if path else ''}: {sorted(names)}"
        )
    kwargs = {k: _convert(hints[k], v, f"{path}.{k}" if path else k) for k, v in data.items()}
    return cls(**kwargs)


def to_dict(cfg: Any) -> dict[str, Any]:
    """Plain-dict form (for YAML, JSON and checkpoints)."""
    return dataclasses.asdict(cfg)


def to_yaml(cfg: DiregConfig) -> str:
    """The whole resolved config as YAML, in schema order (``direg config``); ``load_config`` of
    this text gives ``cfg`` back."""

    class _Dumper(yaml.SafeDumper):
        pass

    # Lists inline ([32, 64]), mappings as blocks: reads like the files under config/.
    _Dumper.add_representer(
        list, lambda d, v: d.represent_sequence("tag:yaml.org,2002:seq", v, flow_style=True)
    )
    return yaml.dump(
        to_dict(cfg), Dumper=_Dumper, sort_keys=False, default_flow_style=False, width=100
    )


def merge(base: dict[str, Any], override: dict[str, Any]) -> dict[str, Any]:
    """Recursive dict merge, override wins."""
    out = dict(base)
    for k, v in override.items():
        out[k] = merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def load_config(
    path: str | Path | None = None, overrides: dict[str, Any] | None = None
) -> DiregConfig:
    """The defaults, overridden by a YAML file or preset name (``paper``; see ``presets.py``), then
    by ``overrides``; validated."""
    data: dict[str, Any] = {}
    if path is not None:
        from direg_core.presets import resolve_config

        p = resolve_config(path)
        try:
            data = yaml.safe_load(p.read_text()) or {}
        except yaml.YAMLError as e:
            raise ConfigError(f"config file {p} is not valid YAML: {e}") from None
        if not isinstance(data, dict):
            raise ConfigError(f"config file {p} must hold a mapping at top level")
    if overrides:
        data = merge(data, overrides)
    cfg = from_dict(DiregConfig, data)
    validate(cfg)
    return cfg


def parse_override(text: str) -> dict[str, Any]:
    """``train.lr=0.05`` -> ``{'train': {'lr': 0.05}}`` (value parsed as YAML)."""
    if "=" not in text:
        raise ConfigError(f"override '{text}' must look like key.path=value")
    key, raw = text.split("=", 1)
    return nested(key.strip(), yaml.safe_load(raw))


def nested(key: str, value: Any) -> dict[str, Any]:
    """``("train.lr", 0.05)`` -> ``{'train': {'lr': 0.05}}``."""
    out: dict[str, Any] = {}
    cur = out
    parts = key.split(".")
    for p in parts[:-1]:
        cur = cur.setdefault(p, {})
    cur[parts[-1]] = value
    return out


def with_overrides(cfg: DiregConfig, flat: dict[str, Any]) -> DiregConfig:
    """``cfg`` with ``{"ransac.prior_sigma_m": 2.0, ...}`` applied and validated (a bad key or
    value is a ``ConfigError`` naming it): the nodes' overrides of a checkpoint's config."""
    data: dict[str, Any] = {}
    for key, value in flat.items():
        data = merge(data, nested(key, value))
    return _with_nested(cfg, data)


def _with_nested(cfg: DiregConfig, overrides: dict[str, Any]) -> DiregConfig:
    """``cfg`` with nested ``overrides`` merged in and the result validated."""
    out = from_dict(DiregConfig, merge(to_dict(cfg), overrides))
    validate(out)
    return out


# The sections a registration reads. With a checkpoint (direg eval / register / align --set,
# register_node's parameters) only these may change: the network and its voxels are the
# checkpoint's.
REGISTRATION_SECTIONS = ("matching", "ransac", "icp", "registrar", "eval")


def registration_overrides(overrides: dict[str, Any], command: str) -> dict[str, Any]:
    """The registration sections of nested ``--set`` overrides for a command that registers
    with a checkpoint's config; any other key is a ``ConfigError`` naming it (it would be
    ignored)."""
    other = sorted(k for k in overrides if k not in REGISTRATION_SECTIONS)
    if other:
        raise ConfigError(
            f"{command}: --set {', '.join(f'{k}.*' for k in other)} does not apply; "
            "the checkpoint's network and voxels stay as trained, only "
            f"{', '.join(f'{k}.*' for k in REGISTRATION_SECTIONS)} can be set"
        )
    return overrides


def with_registration(cfg: DiregConfig, overrides: dict[str, Any] | None) -> DiregConfig:
    """A checkpoint's ``cfg`` with nested registration ``overrides`` applied and validated
    (None or empty: ``cfg`` itself)."""
    if not overrides:
        return cfg
    return _with_nested(cfg, registration_overrides(overrides, "registering with a checkpoint"))


def parse_overrides(texts: list[str] | None) -> dict[str, Any]:
    """Several ``key.path=value`` overrides (``--set``, repeatable) merged into one mapping."""
    out: dict[str, Any] = {}
    for text in texts or []:
        out = merge(out, parse_override(text))
    return out
