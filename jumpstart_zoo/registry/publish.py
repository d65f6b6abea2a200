"""Atomic publishing of run directories into a local zoo.

1. Every run is validated (config, provenance, ids, dataset/action-space agreement) and, by
   default, rebuilt through its backend so broken weights are refused — all before any write.
2. Files are copied into ``<zoo>/.staging/<unique>/``, the model card is rendered, and each
   file's sha256 and size are computed. The folder's final name is content-addressed
   (``policies/<id>/<digest of the four hashes>``, :mod:`jumpstart_zoo.artifacts.layout`), so
   a folder, once published, never changes.
3. Under the zoo lock (``<zoo>/.zoo.lock``): the manifest is brought up to date (only the Delta
   commits made since this process last looked are read), conflicts are checked, the staged
   folders are renamed to their new names — beside, never over, the folders the current
   manifest references — and the new rows are appended as one Delta commit
   (:mod:`jumpstart_zoo.manifest.delta`): the only commit point, whose cost does not grow with
   the zoo. A crash anywhere before it leaves the old manifest and every old byte in place; a
   failure undoes the renames. Every :data:`~jumpstart_zoo.manifest.delta.COMPACT_EVERY` data
   files the publish also compacts the table and refreshes ``manifests/policies.parquet``.
4. After the commit, still under the lock, folders of the published ids that the manifest no
   longer references (replaced versions, leftovers of crashed publishers) are collected.
   A reader that was reading a replaced version meanwhile re-reads the new manifest.

Two publishers at once serialize on the lock; neither loses a row. A sweep trial
(``provenance.study`` set) may replace only a row of its own study; nothing else replaces a
published row without ``overwrite``.
"""

from __future__ import annotations

import contextlib
import datetime as _dt
import os
import shutil
import uuid
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pyarrow as pa
import pyarrow.compute as pc

from .. import catalog
from ..artifacts.files import CARD_FILE, RUN_FILES, read_run, read_tensors
from ..artifacts.layout import POLICIES_DIR, artifact_path, legacy_path
from ..artifacts.model_card import render_card
from ..errors import ArtifactError, InvalidPolicyId, PolicyExists, ZooNotFound
from ..hashing import sha256_file
from ..ids import PolicyId, format_policy_id, parse_policy_id
from ..manifest.delta import ManifestLog, log_for
from ..manifest.migrate import writable_log
from ..manifest.schema import ARTIFACT_FILES, OPTIONAL_FILES, rows_to_table, version_column
from ..manifest.store import LOCK_NAME, LOCK_TIMEOUT_S, zoo_lock
from ..versions import TRACKED_PACKAGES
from .roots import LocalRoot, ZooRoot, open_root

__all__ = ["LOCK_NAME", "LOCK_TIMEOUT_S", "STAGING_DIR", "PreparedRun", "prepare_run", "publish_runs",
           "record_failed_run", "set_alias", "collect_garbage", "zoo_lock"]

STAGING_DIR = ".staging"


@dataclass
class PreparedRun:
    """A validated run ready to stage.

    Attributes:
        source: the run directory.
        policy_id: the id it will be published under.
        config: config.json.
        provenance: provenance.json.
        aliases: aliases this row will carry (moved off other rows of its algorithm/dataset).
        preview: a short rollout preview (MP4) to publish beside the four files, or None.
    """

    source: Path
    policy_id: PolicyId
    config: dict[str, Any]
    provenance: dict[str, Any]
    aliases: list[str]
    preview: Path | None = None


def _writable_root(zoo: str | Path | ZooRoot | None) -> LocalRoot:
    """The zoo as a local root, or ZooNotFound: hf:// zoos are read-only here."""
    root = open_root(zoo)
    if not isinstance(root, LocalRoot):
        raise ZooNotFound(root.url, "hf:// zoos are read-only from this library: publish to a "
                                    "local zoo, then upload that folder to the Hub")
    return root


def _default_selector(provenance: Mapping[str, Any]) -> str:
    if provenance.get("trial") is not None:
        return f"trial-{provenance['trial']}"
    if provenance.get("seed") is not None:
        return f"seed-{provenance['seed']}"
    raise ArtifactError("provenance.json", "the run has neither a trial nor a seed number: "
                                           "pass an explicit policy id")


#: Largest rollout preview published with a policy (bytes).
MAX_PREVIEW_BYTES = 32 * 1024**2


def check_preview(path: str | Path) -> Path:
    """A preview file fit to publish: a regular MP4 file (``ftyp`` box), not too large.

    At most :data:`MAX_PREVIEW_BYTES`.

    Raises:
        ArtifactError: missing, a symlink or not a regular file, too large, or not MP4.
    """
    import stat as _stat

    path = Path(path)
    try:
        st = os.lstat(path)
    except FileNotFoundError:
        raise ArtifactError(str(path), "the preview file does not exist") from None
    if not _stat.S_ISREG(st.st_mode):
        raise ArtifactError(str(path), "a preview must be a regular file (not a symlink, FIFO "
                                       "or folder)")
    if st.st_size > MAX_PREVIEW_BYTES:
        raise ArtifactError(str(path), f"the preview is {st.st_size} bytes; at most "
                                       f"{MAX_PREVIEW_BYTES} are published")
    with open(path, "rb") as f:
        head = f.read(12)
    if len(head) < 12 or head[4:8] != b"ftyp":
        raise ArtifactError(str(path), "the preview is not an MP4 file (no 'ftyp' box)")
    return path


def prepare_run(run_dir: str | Path, *, policy_id: str | None = None,
                aliases: Sequence[str] = (), verify: bool = True,
                preview: str | Path | None = None) -> PreparedRun:
    """Validate one run directory for publishing (no writes).

    The id defaults to ``<algorithm>/<dataset>/trial-<n>`` (or ``seed-<k>`` when the run has no
    trial number).

    Raises:
        ArtifactError: missing/malformed files, weights that do not load, an action space that
            does not match the dataset's.
        InvalidPolicyId: an explicit id that is malformed or disagrees with the run's
            algorithm/dataset, or an alias given as a selector.
    """
    src = Path(run_dir)
    config, provenance = read_run(src)
    entry = catalog.get(provenance["dataset"]["name"])
    if policy_id is None:
        text = format_policy_id(config["algorithm"], entry.dataset, _default_selector(provenance))
    else:
        text = policy_id
    pid = parse_policy_id(text)
    if pid.revision:
        raise InvalidPolicyId(text, "revision", "a published id carries no revision")
    if pid.kind == "alias":
        raise InvalidPolicyId(text, "selector", "publish under trial-<n> or seed-<k>; pass the "
                                                "alias through aliases=[...]", ["trial-0", "seed-0"])
    if pid.algorithm != config["algorithm"] or pid.dataset != entry.dataset:
        raise InvalidPolicyId(text, "id", f"the run is {config['algorithm']} on {entry.dataset}")
    kind = "discrete" if config["action_space"]["type"] == "discrete" else "continuous"
    if kind != entry.action_space:
        raise ArtifactError(str(src), f"a {kind}-action policy cannot be published for "
                                      f"{entry.dataset}, whose actions are {entry.action_space}")
    for alias in aliases:
        if parse_policy_id(format_policy_id(pid.algorithm, pid.dataset, alias)).kind != "alias":
            raise InvalidPolicyId(alias, "selector", f"'{alias}' is not an alias")
    if verify:
        from ..backends import get_backend

        config_bytes = (src / "config.json").read_bytes()
        tensors = read_tensors((src / "model.safetensors").read_bytes(), config_bytes,
                               str(src / "model.safetensors"))
        get_backend(config["backend"]).build(config, tensors)
    return PreparedRun(source=src, policy_id=pid, config=config, provenance=provenance,
                       aliases=list(dict.fromkeys(aliases)),
                       preview=check_preview(preview) if preview is not None else None)


def _row(run: PreparedRun, folder: Path) -> dict[str, Any]:
    """Manifest row of a staged run."""
    entry = catalog.get(run.provenance["dataset"]["name"])
    prov = run.provenance
    ev = prov.get("evaluation") or {}
    row: dict[str, Any] = {
        "policy_id": run.policy_id.base,
        "algorithm": run.policy_id.algorithm,
        "dataset": entry.dataset,
        "minari_id": entry.minari_id,
        "collection": entry.collection,
        "expert_source": entry.expert_source,
        "action_space": entry.action_space,
        "selector": run.policy_id.selector,
        "selector_kind": run.policy_id.kind,
        "trial": prov.get("trial"),
        "seed": prov.get("seed"),
        "aliases": list(run.aliases),
        "status": "published",
        "backend": run.config["backend"],
        "hyperparameters": run.config["hyperparameters"],
        "search": prov.get("search"),
        "study": prov.get("study"),
        "gradient_steps": prov.get("gradient_steps"),
        "epochs": prov.get("epochs"),
        "wall_time_s": prov.get("wall_time_s"),
        "dataset_sha256": prov["dataset"].get("sha256"),
        "normalized_score": ev.get("normalized_score"),
        "return_mean": ev.get("return_mean"),
        "return_std": ev.get("return_std"),
        "n_episodes": len(ev["returns"]) if ev.get("returns") is not None else ev.get("n_episodes"),
        "protocol_id": ev.get("protocol_id"),
        "code_commit": prov.get("code_commit"),
        "created_at": _dt.datetime.fromisoformat(prov["created_at"]),
    }
    libs = prov.get("libraries", {})
    for package in TRACKED_PACKAGES:
        row[version_column(package)] = libs.get(package)
    hashes = {}
    for short, name in {**ARTIFACT_FILES, **OPTIONAL_FILES}.items():
        path = folder / name
        if short in OPTIONAL_FILES and not path.exists():
            continue
        hashes[short] = row[f"{short}_sha256"] = sha256_file(path)
        row[f"{short}_size"] = path.stat().st_size
    row["artifact_path"] = artifact_path(run.policy_id.base, hashes)
    return row


def _stage(run: PreparedRun, staging: Path) -> tuple[Path, dict[str, Any]]:
    folder = staging / f"{os.getpid()}-{uuid.uuid4().hex}"
    folder.mkdir(parents=True)
    try:
        for name in RUN_FILES:
            shutil.copyfile(run.source / name, folder / name)
        video = None
        if run.preview is not None:
            check_preview(run.preview)  # again: it may have changed since prepare_run
            video = OPTIONAL_FILES["preview"]
            shutil.copyfile(run.preview, folder / video)
            if os.path.getsize(folder / video) > MAX_PREVIEW_BYTES:
                raise ArtifactError(str(run.preview), "the preview grew while it was copied")
        card = render_card(run.policy_id.base, run.config, run.provenance, video=video)
        (folder / CARD_FILE).write_text(card, encoding="utf-8")
        return folder, _row(run, folder)
    except BaseException:
        shutil.rmtree(folder, ignore_errors=True)
        raise


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _collect_stale_staging(staging: Path) -> None:
    """Under the lock: remove staging entries left by publishers that died mid-publish."""
    if not staging.is_dir():
        return
    for entry in staging.iterdir():
        head = entry.name.split("-", 1)[0]
        if head.isdigit() and int(head) != os.getpid() and not _pid_alive(int(head)):
            shutil.rmtree(entry, ignore_errors=True)


def _remove_staging(staging: Path) -> None:
    try:
        staging.rmdir()  # only when empty: another publisher may be staging too
    except OSError:
        pass


def _move_aliases(table: pa.Table, runs: Sequence[PreparedRun]) -> pa.Table:
    """Take each new run's aliases off the other rows of its algorithm/dataset."""
    moving = {(r.policy_id.algorithm, r.policy_id.dataset): set(r.aliases) for r in runs if r.aliases}
    if not moving or table.num_rows == 0:
        return table
    algos = table.column("algorithm").to_pylist()
    dsets = table.column("dataset").to_pylist()
    aliases = table.column("aliases").to_pylist()
    new = [
        [a for a in (al or []) if a not in moving.get((alg, ds), set())]
        for alg, ds, al in zip(algos, dsets, aliases, strict=True)
    ]
    idx = table.column_names.index("aliases")
    return table.set_column(idx, "aliases", pa.array(new, type=pa.list_(pa.string())))


def _refused(table: pa.Table, runs: Sequence[PreparedRun], overwrite: bool,
             replace_own_trials: bool) -> tuple[str, str] | None:
    """``(id, reason)`` of the first run that may not replace the row already there, if any."""
    ids = [r.policy_id.base for r in runs]
    present = table.filter(pc.is_in(table.column("policy_id"), value_set=pa.array(ids, pa.string())))
    if overwrite or not present.num_rows:
        return None
    studies = {r.policy_id.base: r.provenance.get("study") for r in runs}
    for pid, study in zip(present.column("policy_id").to_pylist(),
                          present.column("study").to_pylist(), strict=True):
        mine = studies[pid]
        if replace_own_trials and mine is not None and study == mine:
            continue
        if replace_own_trials and mine is not None:
            return pid, (f"it belongs to study {study!r}, not {mine!r}: trial numbers are only "
                         "unique within one study; continue that study or use another zoo")
        return pid, ""
    return None


def publish_runs(runs: Sequence[PreparedRun], zoo: str | Path | ZooRoot | None = None, *,
                 overwrite: bool = False, replace_own_trials: bool = False) -> list[str]:
    """Publish prepared runs into a local zoo in one manifest commit.

    Args:
        runs: from :func:`prepare_run`.
        zoo: the local zoo (created if missing; default ``$JUMPSTART_ZOO_HOME/zoo``).
        overwrite: replace policies whose ids are already published.
        replace_own_trials: without ``overwrite``, a run whose provenance names a ``study`` may
            still replace a row recorded by that same study (a resumed sweep), never another's.

    Returns:
        The published policy ids.

    Raises:
        ZooNotFound: the zoo is not a local folder (``hf://`` zoos are read-only here).
        PolicyExists: an id is already published and may not be replaced.
        InvalidPolicyId: two runs share an id.
        ZooLocked: the zoo lock could not be taken in time.
    """
    root = _writable_root(zoo)
    ids = [r.policy_id.base for r in runs]
    dupes = sorted({i for i in ids if ids.count(i) > 1})
    if dupes:
        raise InvalidPolicyId(dupes[0], "id", "the same id is published twice in one call")
    if not runs:
        return []
    log = writable_log(root.path)
    pairs = {(r.policy_id.algorithm, r.policy_id.dataset) for r in runs if r.aliases}
    if log is not None:
        refused = _refused(log.rows_for(ids, pairs), runs, overwrite, replace_own_trials)
        if refused:
            raise PolicyExists(refused[0], root.url, refused[1])

    root.path.mkdir(parents=True, exist_ok=True)
    staging = root.path / STAGING_DIR
    staged: list[tuple[PreparedRun, Path, dict[str, Any]]] = []
    try:
        for run in runs:
            folder, row = _stage(run, staging)
            staged.append((run, folder, row))
        new_rows = rows_to_table([row for _, _, row in staged])  # validates before the lock
        with zoo_lock(root.path):
            _collect_stale_staging(staging)
            log = writable_log(root.path) or log_for(root.path)
            table = log.rows_for(ids, pairs)
            refused = _refused(table, runs, overwrite, replace_own_trials)
            if refused:
                raise PolicyExists(refused[0], root.url, refused[1])
            _commit(root.path, table, new_rows, staged, staging, log)
            _collect(root.path, new_rows, ids)
            if log.needs_compaction():
                log.compact()
    finally:
        for _, folder, _ in staged:
            shutil.rmtree(folder, ignore_errors=True)
        _remove_staging(staging)
    return ids


def _commit(zoo: Path, table: pa.Table, new_rows: pa.Table,
            staged: Sequence[tuple[PreparedRun, Path, dict[str, Any]]],
            staging: Path, log: ManifestLog) -> None:
    """Under the lock: move staged folders to their new names, then append the rows.

    ``table`` holds the current rows of the published ids and of the alias holders of their
    algorithm/dataset pairs. No folder the current manifest references is moved, renamed or
    written: a new version has a new name. Until the Delta commit, readers see the old zoo whole.
    """
    referenced = set(table.column("artifact_path").to_pylist())
    moved: list[Path] = []     # new folders this commit placed (removed again on failure)
    created: list[Path] = []   # parent folders this commit made
    try:
        for _, folder, row in staged:
            final = zoo / row["artifact_path"]
            if row["artifact_path"] in referenced:
                continue  # the very same bytes are published already (same digest)
            if os.path.lexists(final):  # an unreferenced leftover of a crashed publisher
                aside = staging / f"{os.getpid()}-old-{uuid.uuid4().hex}"
                os.replace(final, aside)
                _remove(aside)
            missing = [p for p in reversed(final.parents) if p.is_relative_to(zoo) and not p.exists()]
            final.parent.mkdir(parents=True, exist_ok=True)
            created.extend(missing)
            os.replace(folder, final)
            moved.append(final)
        keep = pc.invert(pc.is_in(table.column("policy_id"),
                                  value_set=pa.array([r["policy_id"] for _, _, r in staged])))
        others = table.filter(keep)
        moved_off = _move_aliases(others, [r for r, _, _ in staged])
        changed = pc.invert(pc.equal(pc.list_value_length(others.column("aliases")),
                                     pc.list_value_length(moved_off.column("aliases"))))
        log.append(pa.concat_tables([moved_off.filter(pc.fill_null(changed, False)), new_rows]))
    except BaseException:
        for final in reversed(moved):
            _remove(final)
        for parent in reversed(created):
            with contextlib.suppress(OSError):
                parent.rmdir()
        raise


def _remove(path: Path) -> None:
    """Delete a file, symlink or folder (never following a symlink)."""
    if path.is_symlink() or path.is_file():
        path.unlink(missing_ok=True)
    else:
        shutil.rmtree(path, ignore_errors=True)


def _collect(zoo: Path, table: pa.Table, policy_ids: Sequence[str]) -> None:
    """Under the lock, after a commit: delete the unreferenced content of ``policies/<id>/``.

    That is replaced versions, a legacy layout's files and crashed publishers' leftovers.
    """
    referenced = set(table.column("artifact_path").to_pylist())
    policies = zoo / POLICIES_DIR
    for pid in policy_ids:
        folder = policies / pid
        if folder.is_symlink() or not folder.is_dir():
            continue
        legacy_live = legacy_path(pid) in referenced
        for entry in folder.iterdir():
            rel = f"{legacy_path(pid)}/{entry.name}"
            is_dir = entry.is_dir() and not entry.is_symlink()
            if (is_dir and rel not in referenced) or (not is_dir and not legacy_live):
                _remove(entry)
        for parent in (folder, folder.parent, folder.parent.parent):
            if parent == policies:
                break
            try:
                parent.rmdir()  # only when empty
            except OSError:
                break


def collect_garbage(zoo: str | Path | ZooRoot | None = None) -> int:
    """Delete every artifact folder of a local zoo that its manifest does not reference.

    Returns:
        How many ``policies/<algorithm>/<dataset>/<selector>`` folders were looked at.

    Raises:
        ZooNotFound: not a local zoo; ZooLocked: the lock could not be taken.
    """
    root = _writable_root(zoo)
    policies = root.path / POLICIES_DIR
    if not policies.is_dir():
        return 0
    with zoo_lock(root.path):
        _collect_stale_staging(root.path / STAGING_DIR)
        _remove_staging(root.path / STAGING_DIR)
        log = writable_log(root.path)
        table = log.read()[0] if log is not None else rows_to_table([])
        ids = ["/".join(p.relative_to(policies).parts) for p in policies.glob("*/*/*")
               if p.is_dir() and not p.is_symlink()]
        _collect(root.path, table, ids)
    return len(ids)


def record_failed_run(zoo: str | Path | ZooRoot | None, policy_id: str, *,
                      hyperparameters: dict[str, Any], reason: str, trial: int | None = None,
                      seed: int | None = None, search: str | None = None,
                      study: str | None = None) -> None:
    """Record a run that crashed or diverged: a manifest row with ``status="failed"``, no files.

    The id stays unusable for ``load`` (``PolicyNotFound`` says the run failed); publishing a
    later successful run under the same id needs ``overwrite`` (or, for a sweep, the same
    ``study``).

    Raises:
        PolicyExists: the id is already published, or recorded by another study; nothing is
            replaced.
    """
    root = _writable_root(zoo)
    pid = parse_policy_id(policy_id)
    entry = catalog.get(pid.dataset)
    row = {
        "policy_id": pid.base, "algorithm": pid.algorithm, "dataset": entry.dataset,
        "minari_id": entry.minari_id, "collection": entry.collection,
        "expert_source": entry.expert_source, "action_space": entry.action_space,
        "selector": pid.selector, "selector_kind": pid.kind, "trial": trial, "seed": seed,
        "aliases": [], "status": "failed", "backend": "d3rlpy",
        "hyperparameters": hyperparameters, "failure": reason[:2000], "search": search,
        "study": study, "created_at": _dt.datetime.now(_dt.UTC),
    }
    new = rows_to_table([row])
    root.path.mkdir(parents=True, exist_ok=True)
    with zoo_lock(root.path):
        log = writable_log(root.path) or log_for(root.path)
        same = log.rows_for([pid.base], set())
        if same.num_rows:
            status, owner = same.column("status")[0].as_py(), same.column("study")[0].as_py()
            if status == "published":
                raise PolicyExists(pid.base, root.url, "a failed run does not replace a "
                                                      "published policy")
            if owner != study:
                raise PolicyExists(pid.base, root.url, f"it was recorded by study {owner!r}")
        log.append(new)


def set_alias(zoo: str | Path | ZooRoot | None, policy_id: str, alias: str) -> None:
    """Point ``alias`` (``best``/``p95``) of a policy's algorithm/dataset at that policy.

    Raises:
        InvalidPolicyId: ``alias`` is not an alias.
        PolicyNotFound: the policy is not published in the zoo.
    """
    from ..errors import PolicyNotFound

    root = _writable_root(zoo)
    pid = parse_policy_id(policy_id)
    if parse_policy_id(format_policy_id(pid.algorithm, pid.dataset, alias)).kind != "alias":
        raise InvalidPolicyId(alias, "selector", f"'{alias}' is not an alias")
    with zoo_lock(root.path):
        log = writable_log(root.path)
        if log is None:
            raise PolicyNotFound(pid.base, root.url)
        table = log.rows_for([pid.base], {(pid.algorithm, pid.dataset)})
        ids = table.column("policy_id").to_pylist()
        if pid.base not in ids:
            raise PolicyNotFound(pid.base, root.url)
        algos = table.column("algorithm").to_pylist()
        dsets = table.column("dataset").to_pylist()
        aliases = table.column("aliases").to_pylist()
        new, changed = [], []
        for i, al in enumerate(aliases):
            old = list(al or [])
            al = [a for a in old if not (a == alias and algos[i] == pid.algorithm
                                         and dsets[i] == pid.dataset)]
            if ids[i] == pid.base:
                al.append(alias)
            new.append(al)
            changed.append(al != old)
        idx = table.column_names.index("aliases")
        table = table.set_column(idx, "aliases", pa.array(new, type=pa.list_(pa.string())))
        table = table.filter(pa.array(changed, pa.bool_()))
        if table.num_rows:
            log.append(table)
