"""The manifest's explicit pyarrow schema (one row per policy) and row conversion.

Schema version 1. Columns:

- identity: ``policy_id`` (unique), ``algorithm``, ``dataset``, ``minari_id``, ``collection``,
  ``expert_source``, ``action_space``, ``selector``, ``selector_kind``, ``trial``, ``seed``,
  ``aliases`` (list of alias names this row answers to, e.g. ``["best"]``), ``status``
  (``published``; ``failed`` rows record crashed or diverged trials and have no files),
  ``failure`` (why it failed);
- training: ``backend``, ``hyperparameters`` (JSON text, every hyperparameter), and one typed
  column ``hp.<algorithm>.<param>`` per parameter of the study's search spaces, ``search``
  (``tpe``/``random``/None), ``study`` (the sweep a ``trial-<n>`` came from:
  ``<study name>@<storage fingerprint>``; trial numbers are unique within it),
  ``gradient_steps``, ``epochs``, ``wall_time_s``;
- data: ``dataset_sha256`` (content hash of the training data);
- evaluation: ``normalized_score``, ``return_mean``, ``return_std``, ``n_episodes``,
  ``protocol_id``;
- files: ``artifact_path`` (folder, relative to the zoo root: ``policies/<policy id>/<digest>``,
  ``preview_sha256``/``preview_size`` of the optional rollout preview ``preview.mp4`` (null: none),
  the digest a hash of the four file hashes, so a folder's content never changes) and ``<file>_sha256``,
  ``<file>_size`` (bytes) for ``model``, ``config``, ``provenance``, ``card``;
- versions: ``v.<package>`` for the libraries recorded in provenance, ``code_commit``;
- ``created_at`` (UTC timestamp, microseconds).
"""

from __future__ import annotations

import functools
import json
import math
from collections.abc import Mapping
from typing import Any

import pyarrow as pa

from ..errors import ManifestError
from ..search_spaces import typed_params
from ..versions import TRACKED_PACKAGES

__all__ = [
    "SCHEMA_VERSION",
    "SCHEMA_VERSION_KEY",
    "ARTIFACT_FILES",
    "OPTIONAL_FILES",
    "schema",
    "hp_column",
    "version_column",
    "rows_to_table",
    "empty_table",
    "check_schema",
]

SCHEMA_VERSION = 1
SCHEMA_VERSION_KEY = b"jumpstart_zoo.schema_version"

#: The four files of a published policy: manifest short name -> file name.
ARTIFACT_FILES: dict[str, str] = {
    "model": "model.safetensors",
    "config": "config.json",
    "provenance": "provenance.json",
    "card": "README.md",
}

#: Optional files of a published policy: manifest short name -> file name.
OPTIONAL_FILES: dict[str, str] = {"preview": "preview.mp4"}

_ARROW_TYPES = {"float": pa.float64(), "int": pa.int64(), "string": pa.string()}


def hp_column(algorithm: str, param: str) -> str:
    """Name of the typed hyperparameter column for ``param`` of ``algorithm``."""
    return f"hp.{algorithm}.{param}"


def version_column(package: str) -> str:
    """Name of the library-version column for a distribution name."""
    return f"v.{package}"


@functools.lru_cache(maxsize=1)
def schema() -> pa.Schema:
    """The manifest schema, with ``schema_version`` in its metadata."""
    fields: list[pa.Field] = [
        pa.field("policy_id", pa.string(), nullable=False),
        pa.field("algorithm", pa.string(), nullable=False),
        pa.field("dataset", pa.string(), nullable=False),
        pa.field("minari_id", pa.string(), nullable=False),
        pa.field("collection", pa.string(), nullable=False),
        pa.field("expert_source", pa.string(), nullable=False),
        pa.field("action_space", pa.string(), nullable=False),
        pa.field("selector", pa.string(), nullable=False),
        pa.field("selector_kind", pa.string(), nullable=False),
        pa.field("trial", pa.int64()),
        pa.field("seed", pa.int64()),
        pa.field("aliases", pa.list_(pa.string())),
        pa.field("status", pa.string(), nullable=False),
        pa.field("failure", pa.string()),
        pa.field("backend", pa.string(), nullable=False),
        pa.field("hyperparameters", pa.string(), nullable=False),
        pa.field("search", pa.string()),
        pa.field("study", pa.string()),
        pa.field("gradient_steps", pa.int64()),
        pa.field("epochs", pa.int64()),
        pa.field("wall_time_s", pa.float64()),
        pa.field("dataset_sha256", pa.string()),
        pa.field("normalized_score", pa.float64()),
        pa.field("return_mean", pa.float64()),
        pa.field("return_std", pa.float64()),
        pa.field("n_episodes", pa.int64()),
        pa.field("protocol_id", pa.string()),
        pa.field("artifact_path", pa.string()),
    ]
    for short in ARTIFACT_FILES:
        fields.append(pa.field(f"{short}_sha256", pa.string()))
        fields.append(pa.field(f"{short}_size", pa.int64()))
    for short in OPTIONAL_FILES:
        fields.append(pa.field(f"{short}_sha256", pa.string()))
        fields.append(pa.field(f"{short}_size", pa.int64()))
    for package in TRACKED_PACKAGES:
        fields.append(pa.field(version_column(package), pa.string()))
    fields.append(pa.field("code_commit", pa.string()))
    fields.append(pa.field("created_at", pa.timestamp("us", tz="UTC"), nullable=False))
    for algorithm, params in sorted(typed_params().items()):
        for param, kind in sorted(params.items()):
            fields.append(pa.field(hp_column(algorithm, param), _ARROW_TYPES[kind]))
    return pa.schema(fields, metadata={SCHEMA_VERSION_KEY: str(SCHEMA_VERSION).encode()})


def _coerce_hp(value: Any, kind: str, column: str, policy_id: str) -> Any:
    """Typed-column value for one hyperparameter, or ManifestError naming it."""
    if value is None:
        return None
    if kind == "float":
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            raise ManifestError(f"{policy_id}: hyperparameter {column} must be a finite number, "
                                f"got {value!r}")
        return float(value)
    if kind == "int":
        if isinstance(value, bool) or not isinstance(value, int):
            if isinstance(value, float) and value.is_integer():
                return int(value)
            raise ManifestError(f"{policy_id}: hyperparameter {column} must be an integer, "
                                f"got {value!r}")
        return value
    return str(value)


def _complete_row(row: Mapping[str, Any]) -> dict[str, Any]:
    """Fill typed hyperparameter columns from the JSON and check required fields."""
    out = dict(row)
    pid = str(out.get("policy_id"))
    hps = out.get("hyperparameters")
    if isinstance(hps, Mapping):
        hp_dict = dict(hps)
        out["hyperparameters"] = json.dumps(hp_dict, sort_keys=True)
    elif isinstance(hps, str):
        try:
            hp_dict = json.loads(hps)
        except json.JSONDecodeError as exc:
            raise ManifestError(f"{pid}: hyperparameters is not valid JSON: {exc}") from None
    else:
        raise ManifestError(f"{pid}: hyperparameters must be a dict or JSON text, got {hps!r}")
    algorithm = out.get("algorithm")
    for param, kind in typed_params().get(str(algorithm), {}).items():
        column = hp_column(str(algorithm), param)
        out[column] = _coerce_hp(hp_dict.get(param), kind, column, pid)
    for name in schema().names:
        out.setdefault(name, None)
    for f in schema():
        if not f.nullable and out[f.name] is None:
            raise ManifestError(f"{pid}: required manifest column '{f.name}' is missing")
    unknown = set(out) - set(schema().names)
    if unknown:
        raise ManifestError(f"{pid}: unknown manifest columns {sorted(unknown)}")
    return out


def rows_to_table(rows: list[Mapping[str, Any]]) -> pa.Table:
    """Validate rows (dicts keyed by column) and build a table of the manifest schema.

    Raises:
        ManifestError: a required column is missing, a column is unknown, or a value has the
            wrong type; the message names the policy id and the column.
    """
    completed = [_complete_row(r) for r in rows]
    try:
        return pa.Table.from_pylist(completed, schema=schema())
    except (pa.ArrowInvalid, pa.ArrowTypeError, TypeError) as exc:
        raise ManifestError(f"manifest rows do not fit the schema: {exc}") from None


@functools.lru_cache(maxsize=1)
def empty_table() -> pa.Table:
    """A manifest with no rows (one shared, immutable table)."""
    return schema().empty_table()


def check_schema(table: pa.Table, source: str) -> pa.Table:
    """Check a table read from disk is a manifest of a known schema version.

    Newer columns this version does not know raise; missing nullable columns (an older
    writer) are added as nulls so readers see one schema.

    Raises:
        ManifestError: unknown schema version, or incompatible columns.
    """
    meta = table.schema.metadata or {}
    version = meta.get(SCHEMA_VERSION_KEY)
    if version is None:
        raise ManifestError(f"{source} is not a jumpstart-zoo manifest (no schema_version)")
    text = version.decode("ascii", "replace") if isinstance(version, bytes) else str(version)
    if not text.isdigit() or len(text) > 6:
        raise ManifestError(f"{source} has a malformed manifest schema_version {text[:40]!r}; "
                            f"expected an integer (this jumpstart-zoo reads {SCHEMA_VERSION})")
    if int(text) != SCHEMA_VERSION:
        raise ManifestError(f"{source} has manifest schema_version {int(text)}; this "
                            f"jumpstart-zoo reads version {SCHEMA_VERSION}: upgrade the package")
    target = schema()
    if table.schema.equals(target, check_metadata=False):
        return table
    columns = []
    for f in target:
        if f.name in table.column_names:
            col = table.column(f.name)
            if not col.type.equals(f.type):
                raise ManifestError(f"{source}: column {f.name} is {col.type}, expected {f.type}")
            columns.append(col)
        elif f.nullable:
            columns.append(pa.nulls(table.num_rows, f.type))
        else:
            raise ManifestError(f"{source}: required column {f.name} is missing")
    extra = set(table.column_names) - set(target.names)
    if extra:
        raise ManifestError(f"{source}: unknown columns {sorted(extra)} (written by a newer version?)")
    return pa.Table.from_arrays(columns, schema=target)
