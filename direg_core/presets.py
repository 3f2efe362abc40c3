"""Where the shipped YAML files (``config/``) are, the same way in a checkout and in an install.

In a checkout (or an editable install) they are ``config/`` beside ``direg_core/``. An install, by
pip or by colcon, puts them in ``share/direg_ros/config`` under its prefix (``setup.py``'s
``data_files``): the prefix is four levels above this file (``PREFIX/lib/pythonX.Y/site-packages/
direg_core``), ``sys.prefix`` for a pip install into an environment, or one of ``AMENT_PREFIX_PATH``
for a sourced colcon workspace. Nothing falls back silently: a preset that none of them holds is a
``ConfigError`` listing where it looked.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path
from typing import Any

from direg_core.errors import ConfigError

PACKAGE = "direg_ros"
# Parameter files of the nodes live beside the presets but are not DiregConfig files.
NODE_FILE_SUFFIX = "_node"


def _candidates() -> list[Path]:
    here = Path(__file__).resolve().parent
    out = []
    checkout = here.parent
    if (checkout / "package.xml").is_file():
        out.append(checkout / "config")
    prefixes = [here.parents[3] if len(here.parents) > 3 else None, Path(sys.prefix)]
    prefixes += [Path(p) for p in os.environ.get("AMENT_PREFIX_PATH", "").split(os.pathsep) if p]
    out += [p / "share" / PACKAGE / "config" for p in prefixes if p is not None]
    return out


def config_dir() -> Path:
    """The folder holding the shipped config files (see the module docstring for the order)."""
    candidates = _candidates()
    for c in candidates:
        if c.is_dir():
            return c
    raise ConfigError(
        "direg's config folder was not found (looked in: "
        + ", ".join(str(c) for c in candidates)
        + "); reinstall the package"
    )


def preset_names() -> list[str]:
    """The presets one can name with ``--config NAME`` (``paper``, ``3dmatch``, ...)."""
    return sorted(p.stem for p in config_dir().glob("*.yaml") if NODE_FILE_SUFFIX not in p.stem)


def shipped_file(name: str) -> Path:
    """A file of the config folder by name (``register_node_odometry.yaml``); missing: an error."""
    path = config_dir() / name
    if not path.is_file():
        raise ConfigError(f"{name} is not among direg's config files in {path.parent}")
    return path


def resolve_config(name_or_path: str | Path) -> Path:
    """A YAML path for ``--config``: an existing file, else a preset name (``paper`` or
    ``paper.yaml``); anything else is a ``ConfigError`` naming the presets."""
    p = Path(name_or_path)
    if p.is_file():
        return p
    stem = p.name[:-5] if p.name.endswith(".yaml") else p.name
    if p.parent in (Path("."), Path("config")):  # a bare name, or a checkout's config/NAME.yaml
        preset = config_dir() / f"{stem}.yaml"
        if preset.is_file() and NODE_FILE_SUFFIX not in stem:
            return preset
    raise ConfigError(
        f"config file not found: {name_or_path} (a path to a YAML file, or one of "
        f"the presets {preset_names()}; the built-in defaults need no file)"
    )


def node_parameters(name: str, node: str = "register_node") -> dict[str, Any]:
    """The ``ros__parameters`` of ``node`` in the shipped parameter file ``name``, nested
    mappings flattened to dotted names as ROS does (``ransac.max_correction_m``)."""
    import yaml

    path = shipped_file(name)
    try:
        params = (yaml.safe_load(path.read_text()) or {})[node]["ros__parameters"]
    except (KeyError, TypeError):
        raise ConfigError(f"{path}: no '{node}: ros__parameters:' mapping") from None

    def flat(d: dict[str, Any], prefix: str = "") -> dict[str, Any]:
        out: dict[str, Any] = {}
        for k, v in d.items():
            out.update(flat(v, f"{prefix}{k}.") if isinstance(v, dict) else {f"{prefix}{k}": v})
        return out

    return flat(params)
