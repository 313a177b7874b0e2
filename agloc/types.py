"""Type aliases the modules share."""

from __future__ import annotations

from typing import Any, TypeAlias

JsonObject: TypeAlias = dict[str, Any]
"""A JSON object: what ``json.loads`` gives for ``{...}``, what a record's ``to_json`` returns for
``json.dumps``. The type of a JSON boundary (a work or release file, a Prefect artifact or result, a
flow's parameters); between the stages the same data travels as a typed record or summary."""
