"""The :class:`Registry`: a zoo's manifest, id resolution, verified loading and info."""

from __future__ import annotations

import threading
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, TypeVar

import pyarrow as pa
import pyarrow.compute as pc

from ..artifacts.files import (
    CARD_FILE,
    CONFIG_FILE,
    MODEL_FILE,
    PROVENANCE_FILE,
    parse_json,
    read_tensors,
    validate_config,
    validate_provenance,
)
from ..errors import ArtifactError, IntegrityError, PolicyNotFound, ZooNotFound, close_matches
from ..hashing import sha256_bytes
from ..ids import PolicyId, parse_policy_id
from ..manifest.delta import is_delta_zoo
from ..manifest.query import LIST_COLUMNS, filter_table, to_frame
from ..manifest.schema import ARTIFACT_FILES, OPTIONAL_FILES
from ..manifest.validate import check_row_path
from .roots import LocalRoot, ZooRoot, open_root

if TYPE_CHECKING:
    import pandas as pd

    from ..policy import Policy

__all__ = ["Registry", "PolicyInfo", "registry_for"]

_T = TypeVar("_T")
#: Reads retried when a concurrent publish replaced the manifest under them.
_READ_RETRIES = 4


@dataclass
class PolicyInfo:
    """Everything the zoo knows about one policy.

    Attributes:
        policy_id: the concrete id (an alias resolved).
        requested: the id as asked for.
        zoo: the zoo url.
        row: the manifest row (column → value).
        config: config.json (verified).
        provenance: provenance.json (verified).
        files: ``[{"name", "path", "sha256", "size", "verified", "problem"}]``, one per file
            the manifest lists (``config.json``, ``model.safetensors``, ``provenance.json``,
            ``README.md``, and ``preview.mp4`` when published). ``sha256`` and ``size`` are the
            manifest's; ``verified`` is True only when the file's bytes were read here (bounded
            by that size) and their sha256 equals it; otherwise ``problem`` says why, as
            ``"<ErrorType>: <message>"`` (``IntegrityError``: other bytes; ``ArtifactError``:
            missing, not a regular file, a symlink, ...), else None.
    """

    policy_id: str
    requested: str
    zoo: str
    row: dict[str, Any]
    config: dict[str, Any]
    provenance: dict[str, Any]
    files: list[dict[str, Any]] = field(default_factory=list)

    def to_dict(self) -> dict[str, Any]:
        """JSON-able dict (timestamps as ISO strings)."""
        d = asdict(self)
        d["row"] = {k: (v.isoformat() if hasattr(v, "isoformat") else v)
                    for k, v in self.row.items()}
        return d


class Registry:
    """A zoo: its manifest (cached, re-read when the file changes) and its artifacts.

    Args:
        zoo: None (the default local zoo under ``JUMPSTART_ZOO_HOME``), a folder, or
            ``hf://org/name``.
        revision: revision of an ``hf://`` zoo (branch, tag or commit), or of a local zoo (a
            table version of its manifest: the zoo as it was after that commit).
    """

    def __init__(self, zoo: str | Path | ZooRoot | None = None, revision: str | None = None):
        self.root = open_root(zoo, revision)
        self._table: pa.Table | None = None
        self._key: Any = None
        self._lock = threading.Lock()

    @property
    def url(self) -> str:
        """The zoo's location (folder path or ``hf://org/name``)."""
        return self.root.url

    def manifest(self) -> pa.Table:
        """The manifest table, every row validated (cached; re-read when the file is replaced).

        The cache key is the Delta table version (a local zoo), or the identity (device, inode,
        mtime, size) of the Parquet file the table was read from, taken from the open handle, so
        a new commit or a replaced file is always noticed.
        """
        with self._lock:
            if self._table is None or self.root.stat_key() != self._key:
                self._table, self._key = self.root.read_manifest()
            return self._table

    def _legacy_paths(self) -> bool:
        """Whether rows may name legacy ``policies/<id>`` folders: not in a Delta zoo's manifest."""
        return not (isinstance(self.root, LocalRoot) and is_delta_zoo(self.root.path))

    def _retrying(self, fn: Callable[[], _T]) -> _T:
        """Run ``fn``, again if a publish replaced the manifest under it.

        A listed file that vanished because the manifest was replaced meanwhile (and the old
        folder collected) is read again through the new manifest.
        """
        for attempt in range(_READ_RETRIES):
            key = self._key
            try:
                return fn()
            except ArtifactError:
                if attempt == _READ_RETRIES - 1 or self.root.stat_key() == key:
                    raise
        raise AssertionError("unreachable")  # pragma: no cover

    def evaluations(self) -> pa.Table:
        """Evaluation results recorded in this zoo (local zoos; empty for hf:// zoos)."""
        from ..manifest.evaluations import evaluations_schema, read_evaluations
        from .roots import LocalRoot

        if isinstance(self.root, LocalRoot):
            return read_evaluations(self.root.path)
        return evaluations_schema().empty_table()

    def list(self, *, columns: list[str] | None = None, protocol: str | None = None,
             **filters: Any) -> pd.DataFrame:
        """Policies matching ``filters`` (see :func:`~jumpstart_zoo.manifest.query.filter_table`).

        With ``protocol`` (a protocol id) the score columns come from that protocol's recorded
        evaluations instead of the publish-time scores (null where not evaluated).
        """
        table = self.manifest()
        if protocol is not None:
            from ..manifest.evaluations import join_protocol

            table = join_protocol(table, self.evaluations(), protocol)
        table = filter_table(table, **filters)
        return to_frame(table, columns if columns is not None else LIST_COLUMNS)

    def _row(self, table: pa.Table, index: int) -> dict[str, Any]:
        return {name: table.column(name)[index].as_py() for name in table.column_names}

    def resolve(self, policy_id: str | PolicyId) -> dict[str, Any]:
        """The manifest row a policy id (or alias) refers to.

        Aliases: a row whose ``aliases`` lists it; ``best`` without an explicit alias is the
        published row of that algorithm and dataset with the highest normalized score.

        Raises:
            InvalidPolicyId: malformed id.
            PolicyNotFound: no such row; the error names the closest ids in the zoo.
        """
        pid = parse_policy_id(policy_id)
        table = self.manifest()
        if pid.kind == "alias":
            return self._resolve_alias(pid, table)
        idx = pc.index(table.column("policy_id"), pid.base).as_py()
        if idx < 0:
            raise PolicyNotFound(str(pid), self.url, self._suggest(pid, table))
        row = self._row(table, idx)
        if row["status"] != "published":
            raise PolicyNotFound(str(pid), self.url, reason=f"its status is '{row['status']}': "
                                                            f"the run failed ({row['failure']}) "
                                                            "and has no artifact")
        return row

    def _resolve_alias(self, pid: PolicyId, table: pa.Table) -> dict[str, Any]:
        sub = filter_table(table, algorithm=pid.algorithm, dataset=pid.dataset)
        if sub.num_rows:
            flags = [pid.selector in (a or []) for a in sub.column("aliases").to_pylist()]
            tagged = sub.filter(pa.array(flags, type=pa.bool_()))
            if tagged.num_rows:
                return self._row(tagged, 0)
            if pid.selector == "best":
                scored = filter_table(sub, sort="score", top=1)
                if scored.num_rows and scored.column("normalized_score")[0].is_valid:
                    return self._row(scored, 0)
        reason = (f"no policy of {pid.algorithm}/{pid.dataset} carries alias '{pid.selector}'"
                  + (" and none has a normalized score" if pid.selector == "best" else ""))
        raise PolicyNotFound(str(pid), self.url, self._suggest(pid, table), reason=reason)

    def _suggest(self, pid: PolicyId, table: pa.Table) -> list[str]:
        same = filter_table(table, algorithm=pid.algorithm, dataset=pid.dataset, status=None)
        pool = same if same.num_rows else filter_table(table, algorithm=pid.algorithm, status=None)
        if not pool.num_rows:
            pool = table
        ids = pool.column("policy_id").to_pylist()[:20000]
        return close_matches(pid.base, ids)

    def _read_verified(self, row: dict[str, Any], names: tuple[str, ...]) -> tuple[str, dict[str, bytes]]:
        """Read a row's files once each, checked, as ``(folder for messages, {name: bytes})``.

        Reads stay within the checks of :mod:`.safe_read` and every file is compared with the
        manifest's size and sha256.

        The row's ``artifact_path`` must be the canonical folder of its id and hashes
        (:func:`~jumpstart_zoo.manifest.validate.check_row_path`) before anything is read.
        """
        path = check_row_path(row, self.url, legacy_paths=self._legacy_paths())
        folder = f"{self.url}/{path}"
        out: dict[str, bytes] = {}
        lookup = {v: k for k, v in {**ARTIFACT_FILES, **OPTIONAL_FILES}.items()}
        for name in names:
            short = lookup[name]
            data = self.root.read_file(path, name, int(row[f"{short}_size"]))
            expected = row[f"{short}_sha256"]
            actual = sha256_bytes(data)
            if actual != expected:
                raise IntegrityError(f"{folder}/{name}", expected, actual)
            out[name] = data
        return folder, out

    def _read_policy(self, policy_id: str | PolicyId,
                     names: tuple[str, ...]) -> tuple[dict[str, Any], str, dict[str, bytes]]:
        """``(row, folder, {name: bytes})`` of a policy's files, verified, retried across a replace."""
        def read() -> tuple[dict[str, Any], str, dict[str, bytes]]:
            row = self.resolve(policy_id)
            return (row, *self._read_verified(row, names))

        return self._retrying(read)

    def load(self, policy_id: str | PolicyId, *, device: str | None = "cpu") -> Policy:
        """Load a policy by id, every file verified against the manifest first.

        ``device`` (``cpu``, ``cuda``, ``cuda:N``, ``auto``; see
        :func:`~jumpstart_zoo.devices.resolve_device`) is where the policy runs. Weights are
        read from safetensors bytes as CPU tensors whatever device trained them, so a policy
        trained on a GPU loads on a CPU-only machine; ``cpu`` never initializes CUDA.

        Raises:
            DeviceError: a device this machine does not have (checked before any file is read).
            InvalidPolicyId, PolicyNotFound: bad or unknown id.
            IntegrityError: a file's bytes differ from the manifest's sha256 (or the weights
                were written for another config); nothing is loaded.
            ArtifactError: a file is missing or malformed.
        """
        from ..backends import get_backend
        from ..devices import resolve_device

        device = resolve_device(device)
        row, folder, data = self._read_policy(policy_id, (CONFIG_FILE, MODEL_FILE))
        config = _parsed(validate_config, data, folder, CONFIG_FILE)
        _agrees(row, config, None, folder)
        tensors = read_tensors(data[MODEL_FILE], data[CONFIG_FILE], f"{folder}/{MODEL_FILE}")
        backend = get_backend(config["backend"])
        module = backend.build(config, tensors, device=device)
        files = {CONFIG_FILE: row["config_sha256"], MODEL_FILE: row["model_sha256"]}
        return backend.policy(module, config, policy_id=row["policy_id"], files=files)

    def info(self, policy_id: str | PolicyId) -> PolicyInfo:
        """Manifest row, verified config and provenance, and every listed file, each verified.

        ``config.json`` and ``provenance.json`` are read and verified (a failure raises: their
        content is what info returns). Every other listed file is read too, streamed through
        sha256 within :mod:`.safe_read`'s checks and at most its manifest size: a failure does
        not raise but marks that file ``verified: False`` with its ``problem`` (see
        :class:`PolicyInfo`), so a page can show the policy and warn about the file.

        Raises:
            InvalidPolicyId, PolicyNotFound, IntegrityError, ArtifactError: as :meth:`load`,
                for the config and provenance.
        """
        read_here = (CONFIG_FILE, PROVENANCE_FILE)

        def read() -> tuple[dict[str, Any], str, dict[str, bytes], list[dict[str, Any]]]:
            key = self.root.stat_key()
            row = self.resolve(policy_id)
            folder, data = self._read_verified(row, read_here)
            files = self._checked_files(row, folder, read_here)
            if any(not f["verified"] for f in files) and self.root.stat_key() != key:
                raise ArtifactError(folder, "the manifest changed while its files were checked")
            return row, folder, data, files

        row, folder, data, files = self._retrying(read)
        config = _parsed(validate_config, data, folder, CONFIG_FILE)
        provenance = _parsed(validate_provenance, data, folder, PROVENANCE_FILE)
        _agrees(row, config, provenance, folder)
        return PolicyInfo(policy_id=row["policy_id"], requested=str(policy_id), zoo=self.url,
                          row=row, config=config, provenance=provenance, files=files)

    def _checked_files(self, row: dict[str, Any], folder: str,
                       verified: tuple[str, ...]) -> list[dict[str, Any]]:
        """Every file the row lists, with ``verified`` and ``problem`` (:class:`PolicyInfo`).

        ``verified`` names files already read and verified; the others are hashed here. The
        row's path was checked by :meth:`_read_verified`.
        """
        path = row["artifact_path"]
        local = self.root.fetch(path) if isinstance(self.root, LocalRoot) else None
        files = []
        for short, name in {**ARTIFACT_FILES, **OPTIONAL_FILES}.items():
            expected = row.get(f"{short}_sha256")
            if not expected:
                continue
            size, problem = int(row[f"{short}_size"]), None
            if name not in verified:
                try:
                    actual = self.root.hash_file(path, name, size)
                    if actual != expected:
                        problem = f"IntegrityError: {IntegrityError(f'{folder}/{name}', expected, actual)}"
                except (ArtifactError, IntegrityError, ZooNotFound) as exc:
                    problem = f"{type(exc).__name__}: {exc}"
            files.append({"name": name, "path": str(local / name) if local else f"{folder}/{name}",
                          "sha256": expected, "size": size, "verified": problem is None,
                          "problem": problem})
        return files

    def preview(self, policy_id: str | PolicyId) -> bytes | None:
        """The verified rollout preview (``preview.mp4`` bytes) of a policy; None: it has none."""
        row = self.resolve(policy_id)
        if not row.get("preview_sha256"):
            return None
        return self._read_policy(policy_id, (OPTIONAL_FILES["preview"],))[2][OPTIONAL_FILES["preview"]]

    def card(self, policy_id: str | PolicyId) -> str:
        """The verified model card (README.md) text."""
        data = self._read_policy(policy_id, (CARD_FILE,))[2][CARD_FILE]
        try:
            return data.decode("utf-8")
        except UnicodeDecodeError:
            raise ArtifactError(CARD_FILE, "the model card is not UTF-8 text") from None


def _agrees(row: dict[str, Any], config: dict[str, Any], provenance: dict[str, Any] | None,
            folder: str) -> None:
    """The files say what the manifest row says: same algorithm, backend and dataset.

    Raises:
        ArtifactError: names the file and both values.
    """
    from .. import catalog

    for key in ("algorithm", "backend"):
        if config[key] != row[key]:
            raise ArtifactError(f"{folder}/{CONFIG_FILE}", f"{key} is {config[key]!r} but the "
                                                           f"manifest row says {row[key]!r}")
    if provenance is not None:
        name = catalog.get(provenance["dataset"]["name"]).dataset
        if name != row["dataset"]:
            raise ArtifactError(f"{folder}/{PROVENANCE_FILE}", f"dataset is {name!r} but the "
                                                               f"manifest row says {row['dataset']!r}")


def _parsed(validator: Callable[[Any, str], dict[str, Any]], data: dict[str, bytes], folder: str,
            name: str) -> dict[str, Any]:
    """A verified JSON file of a policy, parsed and checked by ``validator``."""
    where = f"{folder}/{name}"
    return validator(parse_json(data[name], where), where)


_REGISTRIES: dict[tuple[str, str | None], Registry] = {}
_REG_LOCK = threading.Lock()


def registry_for(zoo: str | Path | None = None, revision: str | None = None) -> Registry:
    """A shared :class:`Registry` per (zoo, revision).

    Repeated ``load`` calls reuse its parsed manifest (re-read only when the file changes).
    """
    root = open_root(zoo, revision)
    key = (root.url, root.revision)
    with _REG_LOCK:
        if key not in _REGISTRIES:
            _REGISTRIES[key] = Registry(root)
        return _REGISTRIES[key]
