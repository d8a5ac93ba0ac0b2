"""Base class for every parameter model.

One pydantic model per configurable thing, defaults in code, unknown keys rejected, frozen so
that a parameter set can be hashed into a cache key and passed around without being mutated.

Numbers are bounded centrally, whatever a field's own bounds say: no float anywhere in a
parameter model (nested models, tuples and lists included) may be NaN or infinite, and no number
may exceed +-MAX_PARAMETER_MAGNITUDE (a value that large is a typo, and downstream maths would
overflow or allocate without limit). Fields add their own, tighter bounds (`Field(ge=, le=)`).
"""

from __future__ import annotations

from types import UnionType
from typing import Any, Union, get_args, get_origin

from pydantic import BaseModel, ConfigDict, ValidationError, model_validator

MAX_PARAMETER_MAGNITUDE = 1e15


def _too_large(value: Any) -> bool:
    if isinstance(value, bool):
        return False
    if isinstance(value, int | float):
        return abs(value) > MAX_PARAMETER_MAGNITUDE
    if isinstance(value, tuple | list):
        return any(_too_large(v) for v in value)
    return False


def _is_number_type(annotation: Any) -> bool:
    """int, float or bool, or an optional / union of them without str."""
    if annotation in (int, float, bool):
        return True
    args = get_args(annotation)
    if get_origin(annotation) in (Union, UnionType) and str not in args:
        return any(a in (int, float, bool) for a in args)
    return False


class Params(BaseModel):
    """Frozen, strict-keyed parameter model; subclass it for each configurable thing."""

    model_config = ConfigDict(
        extra="forbid", frozen=True, validate_default=True, allow_inf_nan=False
    )

    @model_validator(mode="before")
    @classmethod
    def _numbers_are_not_text(cls, data: Any) -> Any:
        # pydantic's lax mode reads the TOML string "1.2" as 1.2; a quoted number in a config
        # is a typo or a unit-less paste, so a numeric field refuses text (strict numbers)
        # while tuples still come from TOML arrays and paths from strings.
        if not isinstance(data, dict):
            return data
        for name, field in cls.model_fields.items():
            value = data.get(name)
            if isinstance(value, str) and _is_number_type(field.annotation):
                args = get_args(field.annotation) or (field.annotation,)
                kind = "an integer" if int in args and float not in args else "a number"
                kind = "true or false" if args[0] is bool else kind
                raise ValueError(f"{name}: {value!r} is text, not {kind} (write it without quotes)")
        return data

    @model_validator(mode="after")
    def _bounded_numbers(self) -> Params:
        for name in type(self).model_fields:
            if _too_large(getattr(self, name)):
                raise ValueError(
                    f"{name}: {getattr(self, name)!r} is beyond +-{MAX_PARAMETER_MAGNITUDE:.0e}"
                )
        return self


def describe_validation_error(exc: ValidationError) -> str:
    """One line: the dotted key and the problem of the first error (and how many more), never
    pydantic's multi-line text with its documentation URL."""
    errors = exc.errors()
    first = errors[0]
    key = ".".join(str(p) for p in first["loc"] if not str(p).startswith("function-")) or "(top)"
    what = "unknown key" if first["type"] == "extra_forbidden" else first["msg"]
    more = f" (+{len(errors) - 1} more)" if len(errors) > 1 else ""
    return f"{key}: {what}{more}"
