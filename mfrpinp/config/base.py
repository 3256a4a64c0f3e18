"""The base of every config section and the error an invalid configuration raises."""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict

from mfrpinp.errors import MfrpinpError


class ConfigError(MfrpinpError):
    """Raised for any invalid configuration; the message names the offending field."""


class _Section(BaseModel):
    # Unknown keys are almost always typos ("wheel_raduis"); refuse them.
    model_config = ConfigDict(extra="forbid", frozen=True, validate_default=True)
