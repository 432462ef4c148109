"""The store layout contract: JSON Schemas in `segprep.schemas`, checked whenever a store is opened.

A group is validated as a small document that describes it without reading any data:
{"attributes": <its attributes>, "arrays": {name: {"dtype": "float64" | "str" | ..., "shape": [...]}}}.
"""

from __future__ import annotations

import json
from functools import cache
from importlib import resources

import jsonschema
import zarr

SCHEMA_VERSION = 1


@cache
def load_schema(name: str) -> dict:
    """The JSON Schema `schemas/<name>.schema.json` shipped with segprep."""
    return json.loads(resources.files("segprep.schemas").joinpath(f"{name}.schema.json").read_text())


def has_schema(name: str) -> bool:
    return resources.files("segprep.schemas").joinpath(f"{name}.schema.json").is_file()


def dtype_name(array: zarr.Array) -> str:
    """Array dtype as the schemas spell it: numpy names, and "str" for any string type."""
    dt = array.dtype
    return "str" if getattr(dt, "kind", "") in ("T", "U", "O") else dt.name


def describe_group(group: zarr.Group, arrays: dict[str, zarr.Array] | None = None) -> dict:
    """The document a group schema validates: attributes plus each array's dtype and shape (of `arrays`, the
    group's arrays when the caller has listed them already: a listing reads every array's zarr.json)."""
    arrays = dict(group.arrays()) if arrays is None else arrays
    described = {name: {"dtype": dtype_name(a), "shape": list(a.shape)} for name, a in arrays.items()}
    return {"attributes": dict(group.attrs), "arrays": described}


def schema_errors(name: str, document: dict) -> list[str]:
    """Human-readable violations of schema `name` by `document` (empty when it conforms)."""
    validator = jsonschema.Draft202012Validator(load_schema(name))
    out = []
    for err in sorted(validator.iter_errors(document), key=lambda e: list(e.absolute_path)):
        where = "/".join(str(p) for p in err.absolute_path) or "(top)"
        out.append(f"{where}: {err.message}")
    return out
