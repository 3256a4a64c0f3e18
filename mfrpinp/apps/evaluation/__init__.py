"""Evaluation: scenarios, comparators, the report (``mfrpinp eval``) and benchmarks."""

from __future__ import annotations

import json
from importlib import resources
from typing import Any


def report_schema() -> dict[str, Any]:
    """The JSON schema of report.json (``report.schema.json``, shipped with the package)."""
    return json.loads(resources.files(__package__).joinpath("report.schema.json").read_text())
