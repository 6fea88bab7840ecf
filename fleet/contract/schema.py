"""The base of every config table, and the number types the tables share.

Each part of the fleet owns its tables (`bridges.schema`, `sim.schema`, `fleet.config`); they
all stand on this one base, so every table refuses unknown keys and is immutable alike.
"""

from __future__ import annotations

from typing import Annotated

from pydantic import BaseModel, ConfigDict, Field

FiniteFloat = Annotated[float, Field(allow_inf_nan=False)]
PositiveFloat = Annotated[float, Field(gt=0.0, allow_inf_nan=False)]
NonNegativeFloat = Annotated[float, Field(ge=0.0, allow_inf_nan=False)]


class Table(BaseModel):
    """A TOML table: unknown keys are refused (a typo is named, not ignored), values are frozen."""

    model_config = ConfigDict(extra="forbid", frozen=True)
