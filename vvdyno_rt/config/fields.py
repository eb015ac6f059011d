"""The config's field types: strict numbers within engineering ranges, the strict base model."""

from __future__ import annotations

from vvdyno_rt import errors as _errors

from typing import Annotated, Any, Literal

from pydantic import BaseModel, BeforeValidator, ConfigDict, Field
from pydantic_core import PydanticCustomError



# Numbers are strict: a YAML int is fine for a float field (``mass_kg: 1500``), but a bool (``true``) or a
# string (``'1500'``) is never turned into a number. Every quantity has an engineering range in its Field, so
# ``mass_kg: 1e300`` is refused with the range it should be in.
Finite = Annotated[float, Field(strict=True, allow_inf_nan=False)]
PosFloat = Annotated[float, Field(strict=True, gt=0, allow_inf_nan=False)]
NonNegFloat = Annotated[float, Field(strict=True, ge=0, allow_inf_nan=False)]
StrictInt = Annotated[int, Field(strict=True)]
StrictBool = Annotated[bool, Field(strict=True)]


def Q(*, gt: float | None = None, ge: float | None = None, lt: float | None = None, le: float | None = None) -> Any:
    """A finite float within an engineering range (strict: no bool, no string)."""
    return Annotated[float, Field(strict=True, allow_inf_nan=False, gt=gt, ge=ge, lt=lt, le=le)]


def I(*, ge: int | None = None, le: int | None = None) -> Any:
    """An int within a range (strict: no bool, no float, no string)."""
    return Annotated[int, Field(strict=True, ge=ge, le=le)]


def not_bool(v: Any) -> Any:
    if isinstance(v, bool):
        raise PydanticCustomError("strict_number", "expected a number, not a bool")
    return v


Sign = Annotated[Literal[-1, 1], BeforeValidator(not_bool)]
Name = Annotated[str, Field(strict=True, min_length=1, max_length=200)]


ConfigError = _errors.ConfigError  # defined in vvdyno_rt/errors.py (the CLI catches it from there)


class StrictModel(BaseModel):
    model_config = ConfigDict(extra="forbid", validate_assignment=True, frozen=False)
