"""JSON Schema export: one file per message type, named by its schema id."""

from __future__ import annotations

import json
from pathlib import Path

from rfidnav.schemas.messages import ALL_MODELS


def export_json_schemas(directory: Path) -> list[Path]:
    directory.mkdir(parents=True, exist_ok=True)
    written = []
    for model in ALL_MODELS:
        schema = model.model_json_schema(mode="serialization")
        schema["$id"] = model.schema_id()  # type: ignore[attr-defined]
        schema["$schema"] = "https://json-schema.org/draft/2020-12/schema"
        path = directory / f"{model.schema_id()}.json"  # type: ignore[attr-defined]
        path.write_text(json.dumps(schema, indent=2) + "\n")
        written.append(path)
    return written
