"""The configuration's value types and base model (`fgnss.config`)."""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field

SystemLetter = Literal["G", "R", "E", "C", "J"]
SYSTEMS: tuple[SystemLetter, ...] = ("G", "C")  # gnss.systems by default
SATELLITE_PATTERN = r"^[GRECJ](0[1-9]|[1-9][0-9])$"  # G05, C06, R24: RINEX letter + 2 digits
# value ranges of the numeric keys (a value outside is an error naming the key)
Pos = Annotated[float, Field(gt=0)]
NonNeg = Annotated[float, Field(ge=0)]
Deg90 = Annotated[float, Field(ge=0, le=90)]
Unit = Annotated[float, Field(ge=0, le=1)]
Prob = Annotated[float, Field(gt=0, lt=1)]
PosInt = Annotated[int, Field(ge=1)]
NonNegInt = Annotated[int, Field(ge=0)]


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid", validate_assignment=True, allow_inf_nan=False)
