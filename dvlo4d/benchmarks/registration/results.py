"""The benchmark's name and how its JSON result files are written.

``registration.json``, ``compare.json`` and ``probe.json`` are strict JSON (NaN, which a score of
a constant prediction is, becomes ``null``), indented by 2, and written whole
(:mod:`dvlo4d.runtime.files`): a curve that is being checkpointed can be read at any time.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from dvlo4d.runtime.files import json_ready, write_json

NAME = "registration"


def write_result(path: Path, result: Any) -> Any:
    """``path`` holds ``result`` as strict JSON (NaN -> null), written atomically; returns the
    strict copy."""
    strict = json_ready(result)
    write_json(path, strict, indent=2)
    return strict
