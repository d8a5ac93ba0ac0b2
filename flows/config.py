"""Configuration: TOML files validated by pydantic models, plus dotted `--set` overrides.

Defaults live in the models (in code); a TOML file only overrides them. Unknown keys are
rejected. Every error is one line naming the file, the dotted key and the expected type.
"""

from __future__ import annotations

import re
import tomllib
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any, TypeVar

from pydantic import ValidationError

from ivmp_core.params import Params

M = TypeVar("M", bound=Params)

CONFIG_DIR = Path(__file__).resolve().parents[1] / "configs"


class ConfigError(ValueError):
    """A configuration problem; the message is one line naming file, key and expectation."""


def load_toml(path: Path | str) -> dict[str, Any]:
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"{path}: config file not found")
    try:
        return tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: invalid TOML ({exc})") from None
    except UnicodeDecodeError:
        raise ConfigError(f"{path}: not a text file") from None


def parse_value(text: str) -> Any:
    """A `--set` value as TOML would read it (int, float, bool, array, quoted string), else a string."""
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text


def apply_overrides(data: Mapping[str, Any], sets: Iterable[str]) -> dict[str, Any]:
    """Return a copy of `data` with each `a.b.c=value` applied (sections created as needed)."""
    out = _deep_copy(data)
    for item in sets:
        if "=" not in item:
            raise ConfigError(f"--set {item!r}: expected key=value")
        dotted, _, raw = item.partition("=")
        keys = dotted.strip().split(".")
        if not all(keys):
            raise ConfigError(f"--set {item!r}: empty key segment")
        node = out
        for k in keys[:-1]:
            child = node.setdefault(k, {})
            if not isinstance(child, dict):
                raise ConfigError(f"--set {dotted}: {k} is a value, not a section")
            node = child
        node[keys[-1]] = parse_value(raw.strip())
    return out


def merge(base: Mapping[str, Any], override: Mapping[str, Any]) -> dict[str, Any]:
    """Deep merge: sections merge, values in `override` win."""
    out = _deep_copy(base)
    for k, v in override.items():
        if isinstance(v, Mapping) and isinstance(out.get(k), dict):
            out[k] = merge(out[k], v)
        else:
            out[k] = _deep_copy(v) if isinstance(v, Mapping) else v
    return out


def _deep_copy(data: Mapping[str, Any]) -> dict[str, Any]:
    return {k: _deep_copy(v) if isinstance(v, Mapping) else v for k, v in data.items()}


def build(model: type[M], data: Mapping[str, Any], source: str) -> M:
    """Validate `data` into `model`; errors name the source, the dotted key and the problem."""
    try:
        return model.model_validate(data)
    except ValidationError as exc:
        raise ConfigError(f"{source}: {format_validation_error(exc)}") from None


_FIELD_MESSAGE = re.compile(r"^([a-z_][a-z0-9_]*): (.+)$")


def format_validation_error(exc: ValidationError) -> str:
    parts = []
    for err in exc.errors():
        key = ".".join(str(p) for p in err["loc"]) or "(top level)"
        if err["type"] == "extra_forbidden":
            parts.append(f"unknown key {key}")
        elif err["type"] == "missing":
            parts.append(f"missing key {key}")
        elif err["type"] == "value_error" and (m := _FIELD_MESSAGE.match(str(err["ctx"]["error"]))):
            # A model-level check that names its field ("draws: '100' is text, ..."): one key.
            field = m.group(1) if key == "(top level)" else f"{key}.{m.group(1)}"
            parts.append(f"{field}: {m.group(2)}")
        else:
            got = err.get("input")
            got_txt = f", got {got!r}" if not isinstance(got, dict) else ""
            parts.append(f"{key}: {err['msg'].lower()}{got_txt}")
    more = f" (+{len(parts) - 3} more)" if len(parts) > 3 else ""
    return "; ".join(parts[:3]) + more


def load_model(
    model: type[M],
    path: Path | str | None = None,
    sets: Iterable[str] = (),
    base: Mapping[str, Any] | None = None,
) -> M:
    """Defaults in code <- `base` (e.g. a stored run's config) <- TOML file <- `--set` overrides."""
    data: dict[str, Any] = dict(base or {})
    source = "defaults"
    if path is not None:
        data = merge(data, load_toml(path))
        source = str(path)
    sets = list(sets)
    if sets:
        data = apply_overrides(data, sets)
        source = f"{source} with --set {' '.join(sets)}"
    return build(model, data, source)
