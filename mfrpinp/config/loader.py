"""Loading the configuration: defaults, a YAML file, the environment, ``--set`` overrides.

Every robot parameter, rate, noise level and hyperparameter lives in this package (one module
per group of sections, :mod:`mfrpinp.config` exports them all), with the paper's values as
defaults (Table I for the robot). Services and the core library receive the sub-models they
need; nothing reads a constant from anywhere else.

Sources, later ones win:

1. the defaults in the section modules,
2. a YAML file (``--config FILE`` or ``MFRPINP_CONFIG``),
3. environment variables ``MFRPINP__SECTION__FIELD=value`` (``__`` separates levels; values
   are parsed as YAML scalars, so ``1e-3``, ``true`` and ``[1, 2]`` work),
4. ``--set section.field=value`` options on the command line.

An invalid value fails at start with a :class:`ConfigError` that names the field.
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import yaml
from pydantic import BaseModel, ValidationError

from mfrpinp.config.base import ConfigError
from mfrpinp.config.tree import Config

ENV_PREFIX = "MFRPINP__"


def _set_path(tree: dict[str, Any], dotted: str, value: Any) -> None:
    parts = [p for p in dotted.split(".") if p]
    if not parts:
        raise ConfigError(f"empty config key in override {dotted!r}")
    node = tree
    for p in parts[:-1]:
        child = node.setdefault(p, {})
        if not isinstance(child, dict):
            raise ConfigError(f"config key {dotted!r}: {p!r} is not a section")
        node = child
    node[parts[-1]] = value


def _deep_merge(base: dict[str, Any], extra: Mapping[str, Any]) -> None:
    """Merge ``extra`` into ``base`` in place; mappings merge, everything else replaces."""
    for key, value in extra.items():
        if isinstance(value, Mapping) and isinstance(base.get(key), dict):
            _deep_merge(base[key], value)
        else:
            base[key] = value


def _canonical_key(dotted: str) -> str:
    """Map a dotted key to the fields' real spelling, case-insensitively (env vars are upper)."""
    model: type[BaseModel] | None = Config
    out = []
    for part in dotted.split("."):
        name = part
        if model is not None:
            by_lower = {f.lower(): f for f in model.model_fields}
            name = by_lower.get(part.lower(), part)
            ann = model.model_fields[name].annotation if name in model.model_fields else None
            model = ann if isinstance(ann, type) and issubclass(ann, BaseModel) else None
        out.append(name)
    return ".".join(out)


def _parse_scalar(text: str) -> Any:
    try:
        return yaml.safe_load(text)
    except yaml.YAMLError:
        return text


def _format_validation_error(err: ValidationError) -> str:
    lines = []
    for e in err.errors():
        loc = ".".join(str(p) for p in e["loc"]) or "<root>"
        lines.append(f"  {loc}: {e['msg']} (got {e.get('input')!r})")
    return "invalid configuration:\n" + "\n".join(lines)


def load_config(
    path: str | os.PathLike[str] | None = None,
    overrides: Sequence[str] = (),
    env: Mapping[str, str] | None = None,
) -> Config:
    """Build the configuration from defaults, a YAML file, the environment and overrides.

    Args:
        path: YAML file; ``None`` uses ``$MFRPINP_CONFIG`` when set, else defaults only.
        overrides: ``"section.field=value"`` strings (CLI ``--set``).
        env: environment mapping (defaults to ``os.environ``).

    Raises:
        ConfigError: unreadable file, bad YAML, unknown or invalid field (the field is named).
    """
    env = os.environ if env is None else env
    # Start from the defaults so a file or override that names one field of a mapping (say
    # ukf.sensors.imu.fuse) changes that field and keeps the rest of the defaults.
    tree: dict[str, Any] = Config().model_dump(mode="python")
    path = path if path is not None else env.get("MFRPINP_CONFIG") or None
    if path is not None:
        p = Path(path)
        try:
            loaded = yaml.safe_load(p.read_text()) or {}
        except OSError as exc:
            raise ConfigError(f"cannot read config file {p}: {exc.strerror}") from exc
        except yaml.YAMLError as exc:
            raise ConfigError(f"config file {p} is not valid YAML: {exc}") from exc
        if not isinstance(loaded, dict):
            raise ConfigError(f"config file {p} must hold a mapping at the top level")
        _deep_merge(tree, loaded)
    for key, value in env.items():
        if key.startswith(ENV_PREFIX):
            dotted = _canonical_key(key[len(ENV_PREFIX) :].replace("__", "."))
            _set_path(tree, dotted, _parse_scalar(value))
    for item in overrides:
        key, sep, value = item.partition("=")
        if not sep:
            raise ConfigError(f"override {item!r} must look like section.field=value")
        _set_path(tree, _canonical_key(key.strip()), _parse_scalar(value.strip()))
    try:
        return Config.model_validate(tree)
    except ValidationError as exc:
        raise ConfigError(_format_validation_error(exc)) from None
