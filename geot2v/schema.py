"""The schema of ``profile.json`` (P(V, p) of Sec. 3.1 plus provenance), as JSON Schema.

``PROFILE_SCHEMA`` is standard JSON Schema (draft 2020-12 keywords only: ``type``, ``properties``,
``required``, ``items``, ``additionalProperties``, ``minimum``), so any validator can check a
profile; ``geot2v schema`` prints it. :func:`validate` implements exactly that subset, so the
package checks its own output without a dependency. A metric that could not be computed is
``null`` (NaN in memory) and ``status.notes`` says why.
"""

from __future__ import annotations

NUM = {"type": ["number", "null"]}  # null: not computed (the reason is in status.notes)
NUM_LIST = {"type": "array", "items": NUM}
STR_OR_NULL = {"type": ["string", "null"]}
STR_LIST = {"type": "array", "items": {"type": "string"}}

#: the seven fields of P(V, p) (Sec. 3.1) besides the status, plus the image-distance variants
P_FIELDS = ("flow", "turn", "e_fit", "e_med", "cemr", "sf_gap", "e_deform")
#: the metrics every profile carries (null when not computed), failure records included
METRIC_FIELDS = P_FIELDS + ("psnr_med", "ssim_med", "camera_confidence")

PROFILE_SCHEMA = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": "GeoT2V-Bench clip profile",
    "type": "object",
    "required": [
        "schema_version",
        "clip_id",
        "input",
        "metrics",
        "per_frame",
        "status",
        "provenance",
        "timings",
    ],
    "properties": {
        "schema_version": {"type": "integer", "minimum": 1},
        "clip_id": {"type": "string"},
        "prompt": STR_OR_NULL,
        "prompt_family": {  # A8 (geot2v.families.Compliance); null without a prompt
            "type": ["object", "null"],
            "required": ["family", "compliant", "translation", "rotation", "rule"],
            "properties": {
                "family": {"type": "string"},
                "compliant": {"type": ["boolean", "null"]},
                "translation": NUM,
                "rotation": NUM,
                "rule": {"type": "string"},
                "unit": {"type": "string"},
                "path_family": {"type": "string"},
            },
        },
        "input": {
            "type": "object",
            "required": ["source", "sha256"],
            "properties": {
                "source": {"type": "string"},
                "sha256": STR_OR_NULL,  # null when the input could not be read (a failure record)
                "reader": {"type": "string"},
                "fair_format": {
                    "type": "object",
                    "required": ["n_frames", "size", "fps", "source_indices"],
                    "properties": {
                        "n_frames": {"type": "integer", "minimum": 1},
                        "size": {"type": "integer", "minimum": 1},
                        "fps": {"type": "number"},
                        "source_indices": {"type": "array", "items": {"type": "integer"}},
                        "spatial": {"enum": ["crop", "aspect", "native"]},
                        "temporal_applied": {"enum": ["head", "uniform", "native"]},
                    },
                },
            },
        },
        "metrics": {
            "type": "object",
            "required": list(METRIC_FIELDS),
            "properties": {k: NUM for k in METRIC_FIELDS} | {"distance": {"type": "string"}},
            "additionalProperties": {"type": ["number", "string", "null"]},
        },
        "per_frame": {"type": "object", "additionalProperties": NUM_LIST},
        "status": {
            "type": "object",
            "required": ["ok", "completed", "failed_stage", "reason", "flags", "notes"],
            "properties": {
                "ok": {"type": "boolean"},
                "completed": STR_LIST,
                "failed_stage": STR_OR_NULL,
                "reason": STR_OR_NULL,
                "flags": STR_LIST,
                "notes": {"type": ["array", "object"]},
            },
        },
        "gate": {
            "type": ["object", "null"],
            "properties": {"active": {"type": "boolean"}},
        },  # null before the gate
        # the context descriptors of geot2v.metrics.evidence (DESCRIPTORS), null before their stage
        "video_evidence": {"type": ["object", "null"], "additionalProperties": NUM},
        "provenance": {
            "type": "object",
            "required": ["preset", "backends", "versions", "weights", "config_hash", "seed", "git"],
            "properties": {
                "preset": {"type": "string"},
                "backends": {"type": "object", "additionalProperties": {"type": "string"}},
                "versions": {"type": "object", "additionalProperties": {"type": "string"}},
                "weights": {"type": "object", "additionalProperties": {"type": "string"}},
                "config_hash": {"type": "string"},
                "seed": {"type": "integer"},
                "git": {"type": "string"},
                "stage_versions": {"type": "object", "additionalProperties": {"type": "integer"}},
            },
        },
        "timings": {"type": "object", "additionalProperties": NUM},
    },
}

_TYPES = {"object": dict, "array": list, "string": str, "boolean": bool, "null": type(None)}


def _is(value, name: str) -> bool:
    if name == "integer":
        return isinstance(value, int) and not isinstance(value, bool)
    if name == "number":
        return isinstance(value, (int, float)) and not isinstance(value, bool)
    return isinstance(value, _TYPES[name])


def validate(doc, schema: dict = PROFILE_SCHEMA, path: str = "$") -> list[str]:
    """Every violation of ``schema`` in ``doc``, as ``"<json path>: <problem>"`` (empty: valid)."""
    errors: list[str] = []
    types = schema.get("type")
    if types is not None:
        names = [types] if isinstance(types, str) else types
        if not any(_is(doc, t) for t in names):
            return [f"{path}: expected {' or '.join(names)}, got {type(doc).__name__}"]
    if "minimum" in schema and _is(doc, "number") and doc < schema["minimum"]:
        errors.append(f"{path}: {doc} is below the minimum {schema['minimum']}")
    if isinstance(doc, dict):
        errors += [
            f"{path}: missing required key {k!r}"
            for k in schema.get("required", ())
            if k not in doc
        ]
        props = schema.get("properties", {})
        extra = schema.get("additionalProperties")
        for k, v in doc.items():
            if k in props:
                errors += validate(v, props[k], f"{path}.{k}")
            elif isinstance(extra, dict):
                errors += validate(v, extra, f"{path}.{k}")
    if isinstance(doc, list) and "items" in schema:
        for i, v in enumerate(doc):
            errors += validate(v, schema["items"], f"{path}[{i}]")
    return errors
