"""Import the JumpStart release (``all_results.db`` + ``.d3`` files) into a zoo.

The study's SQLite file has one table per algorithm (``IQL``, ``ReBRAC``, ``BC``, ...) with
columns ``environment`` (the dataset: a Minari id or a catalog short name), ``score`` (the
trial's **raw mean return** over the study's 100 evaluation episodes: the study's tuner reports
the trainer's raw return and nothing normalizes it), ``file_path`` (the ``.d3`` file, relative
to the files folder) and one column per hyperparameter. Each row becomes
``<algorithm>/<dataset>/trial-<n>``, with ``n`` the row's position among that table's rows for
that dataset in ``rowid`` order. Weights are re-saved as safetensors (through the d3rlpy
backend's export), hyperparameters and the score go into config.json/provenance.json and the
manifest.

Scores: the reported return is kept as ``evaluation.reported_return`` and ``return_mean``
(protocol id :data:`RELEASE_PROTOCOL_ID`), and the normalized score is computed from it with
this project's references, ``(R − R_random) / (R_expert − R_random)``, obtained through the
``jumpstart_zoo.references`` entry point (the evaluation harness provides it; this package never
imports the harness) once per dataset per import. Where a dataset is not available locally (or no
provider is installed) ``normalized_score`` stays null and the report says why
(:attr:`ImportReport.unnormalized`); ``jumpstart-eval batch`` can score it later.

Preprocessing: every imported policy carries the ``study`` recipe of its dataset's domain
(:func:`~jumpstart_zoo.preprocessing.study_recipe`): the study's *training* preprocessing
(AntMaze ``[observation, achieved_goal, desired_goal]``, PointMaze/Kitchen ``observation``,
Atari resize-then-gray 4×84×84 uint8), so evaluating it here feeds the inputs it learned on.
The checkpoint's observation shape is checked against that recipe (Atari ``(4, 84, 84)``,
every other domain a vector).

Rows are validated and converted before anything is published; the publish is one atomic
manifest commit. A row's hyperparameter columns that belong to the algorithm's study search
space (``manifests/search_spaces.json``) are validated (type and range) by
:func:`~jumpstart_zoo.train.hyperparameters.validate`; other columns (``target_return``, the
release's bookkeeping) are kept as they are. With ``skip_bad=True`` bad rows (unreadable or
hostile ``.d3`` files, hyperparameters that do not validate, unknown datasets, ...) are reported
and the rest imported. Table names are quoted as SQL identifiers, so any name is read safely.
"""

from __future__ import annotations

import math
import re
import sqlite3
import tempfile
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from importlib.metadata import entry_points
from pathlib import Path
from typing import Any

from .. import catalog, search_spaces
from ..artifacts.files import write_run
from ..artifacts.provenance import make_config, make_provenance
from ..backends import backend_for
from ..datasets.convert import action_space_doc
from ..errors import JumpStartZooError, ReleaseImportError, UnsafePickleError
from ..ids import ALGORITHMS
from ..preprocessing import STUDY_ATARI_SIZE, STUDY_ATARI_STACK, Study, study_recipe
from ..registry.publish import prepare_run, publish_runs
from ..train.hyperparameters import validate

__all__ = ["RELEASE_PROTOCOL_ID", "REFERENCES_GROUP", "STUDY_EVAL_EPISODES", "ImportReport",
           "table_algorithm", "quote_identifier", "find_references_provider", "import_release"]

#: Protocol id recorded for scores taken from the release (not re-evaluated here).
RELEASE_PROTOCOL_ID = "jumpstart-release-db"
#: Entry-point group of references providers: ``provider(dataset) -> {"r_random", "r_expert", ...}``.
REFERENCES_GROUP = "jumpstart_zoo.references"
#: Episodes behind each release score (the study's evaluation: the first 100 to finish).
STUDY_EVAL_EPISODES = 100
ReferencesProvider = Callable[[str], Mapping[str, Any]]
_REQUIRED = ("environment", "score", "file_path")
_TABLE_ALIASES = {"decisiontransformer": "dt", "vqbet": "vqbet", "diffusionpolicy": "diffusion"}


@dataclass
class ImportReport:
    """What an import did.

    Attributes:
        imported: published policy ids.
        skipped: ``(table, rowid, reason)`` of rows not imported (``skip_bad=True`` only).
        ignored_tables: tables that are not algorithm tables.
        normalized: ``{dataset: references used}`` for datasets whose rows got a normalized score.
        unnormalized: ``{dataset: why}`` for datasets whose rows keep only the raw reported
            return (``normalized_score`` null), e.g. the dataset is not available locally.
    """

    imported: list[str] = field(default_factory=list)
    skipped: list[tuple[str, int, str]] = field(default_factory=list)
    ignored_tables: list[str] = field(default_factory=list)
    normalized: dict[str, str] = field(default_factory=dict)
    unnormalized: dict[str, str] = field(default_factory=dict)


def find_references_provider(name: str | None = None) -> ReferencesProvider | None:
    """The installed references provider (``name`` or the first of :data:`REFERENCES_GROUP`)."""
    for ep in entry_points(group=REFERENCES_GROUP):
        if name is None or ep.name == name:
            return ep.load()
    return None


def _references(provider: ReferencesProvider | str, dataset: str,
                cache: dict[str, dict[str, Any] | str]) -> dict[str, Any] | str:
    """A dataset's references (``r_random``, ``r_expert``, ...) or why there are none; cached.

    ``provider`` is the references provider, or the reason there is none.

    Any failure of the provider (not local: FileNotFoundError; an env that cannot be rebuilt)
    becomes the reason: the raw return is imported regardless, unnormalized.
    """
    if dataset in cache:
        return cache[dataset]
    out: dict[str, Any] | str
    if isinstance(provider, str):
        out = provider
    else:
        try:
            got = dict(provider(dataset))
            lo, hi = got.get("r_random"), got.get("r_expert")
            if not all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)
                       for v in (lo, hi)):
                out = f"the references provider returned r_random={lo!r}, r_expert={hi!r}"
            elif hi == lo:
                out = f"degenerate references: r_random = r_expert = {lo!r}"
            else:
                out = got
        except Exception as exc:  # not local, env not rebuildable, ...: keep the raw return
            reason = str(exc) if isinstance(exc, JumpStartZooError) else f"{type(exc).__name__}: {exc}"
            out = f"references unavailable: {reason}"
    cache[dataset] = out
    return out


def _evaluation(reported: float, refs: dict[str, Any] | str, source: str) -> dict[str, Any]:
    """The provenance ``evaluation`` block of an imported row.

    ``reported_return``/``return_mean``: the release's raw ``score`` (undiscounted return, mean
    of the study's 100 episodes); ``normalized_score`` from ``refs`` or None (then
    ``normalized_score_missing`` says why).
    """
    ev: dict[str, Any] = {"protocol_id": RELEASE_PROTOCOL_ID, "reported_return": reported,
                          "return_mean": reported, "n_episodes": STUDY_EVAL_EPISODES,
                          "source": source, "normalized_score": None}
    if isinstance(refs, str):
        ev["normalized_score_missing"] = refs
        return ev
    lo, hi = float(refs["r_random"]), float(refs["r_expert"])
    ev.update(normalized_score=(reported - lo) / (hi - lo), r_random=lo, r_expert=hi,
              references={k: refs[k] for k in ("protocol_id", "dataset_sha256", "env_id",
                                                 "max_episode_steps", "method") if k in refs})
    return ev


def _check_observation_shape(recipe: Study, shape: tuple[int, ...]) -> None:
    """Refuse a checkpoint whose input shape cannot come out of the study recipe of its domain.

    Raises:
        ReleaseImportError: names the shape and the one the recipe produces.
    """
    if recipe.domain == "Atari":
        want = (STUDY_ATARI_STACK, STUDY_ATARI_SIZE, STUDY_ATARI_SIZE)
        if tuple(shape) != want:
            raise ReleaseImportError(f"observation shape {tuple(shape)} does not fit the study's "
                                     f"Atari frames {want}")
    elif len(shape) != 1:
        raise ReleaseImportError(f"observation shape {tuple(shape)} does not fit the study's "
                                 f"{recipe.domain} observations (a vector)")


def table_algorithm(table: str) -> str | None:
    """Study algorithm of a release table name (``ReBRAC`` → ``rebrac``, ``VQ-BeT`` → ``vqbet``)."""
    key = re.sub(r"[^a-z0-9]", "", table.lower())
    key = _TABLE_ALIASES.get(key, key)
    return key if key in ALGORITHMS else None


def _action_space(entry: catalog.DatasetEntry, algo: Any, cache: dict[str, dict[str, Any]]) -> dict[str, Any]:
    """The action-space document of a dataset's env (Box bounds need the real env)."""
    if entry.action_space == "discrete":
        return {"type": "discrete", "n": int(algo.impl.action_size)}
    if entry.env_id not in cache:
        import gymnasium as gym

        from ..env_packages import register_env_packages

        register_env_packages()
        try:
            env = gym.make(entry.env_id)
        except Exception as exc:
            raise ReleaseImportError(f"cannot build env {entry.env_id} of {entry.dataset} to "
                                     f"read its action bounds: {exc}") from None
        cache[entry.env_id] = action_space_doc(env.action_space)
        env.close()
    return cache[entry.env_id]


def quote_identifier(name: str) -> str:
    """``name`` as an SQLite identifier: in double quotes, inner double quotes doubled."""
    return '"' + name.replace('"', '""') + '"'


def _hyperparameters(row: sqlite3.Row, algorithm: str, action_kind: str) -> dict[str, Any]:
    """The row's hyperparameter columns; those of the study's search space validated.

    Raises:
        HyperparameterError: a search-space value of the wrong type or out of range.
        UnknownAlgorithm: the study has no search space for this algorithm and action kind.
        ReleaseImportError: a column holds a BLOB (not a JSON value).
    """
    raw = {k: row[k] for k in row.keys() if k not in (*_REQUIRED, "rowid") and row[k] is not None}
    for k, v in raw.items():
        if not isinstance(v, (int, float, str)):
            raise ReleaseImportError(f"column {k!r} holds a {type(v).__name__}, not a number "
                                     "or text")
    space = {p["name"] for p in search_spaces.params(algorithm, action_kind)}
    clean = validate(algorithm, action_kind, {k: v for k, v in raw.items() if k in space})
    return {k: clean.get(k, v) for k, v in raw.items()}


def _read_tables(db: Path) -> tuple[list[tuple[str, str, sqlite3.Row]], list[str]]:
    """``(rows as (table, algorithm, row), ignored tables)`` of the release, rowid order.

    Raises:
        ReleaseImportError: not an SQLite file, a table without a required column, two tables
            of one algorithm, or a table SQLite cannot read.
    """
    work: list[tuple[str, str, sqlite3.Row]] = []
    ignored: list[str] = []
    owner: dict[str, str] = {}
    try:
        con = sqlite3.connect(db.resolve().as_uri() + "?mode=ro", uri=True)
    except sqlite3.Error as exc:
        raise ReleaseImportError(f"{db} cannot be opened as an SQLite database: {exc}") from None
    try:
        con.row_factory = sqlite3.Row
        try:
            tables = [r[0] for r in con.execute("SELECT name FROM sqlite_master WHERE type='table'")]
        except sqlite3.DatabaseError as exc:
            raise ReleaseImportError(f"{db} is not an SQLite database: {exc}") from None
        for table in sorted(tables):
            algorithm = table_algorithm(table)
            if algorithm is None:
                ignored.append(table)
                continue
            if algorithm in owner:
                raise ReleaseImportError(f"tables {owner[algorithm]!r} and {table!r} both hold "
                                         f"algorithm {algorithm}; a release has one table each")
            owner[algorithm] = table
            try:
                cols = [r[0] for r in con.execute("SELECT name FROM pragma_table_info(?)", (table,))]
                missing = [c for c in _REQUIRED if c not in cols]
                if missing:
                    raise ReleaseImportError(
                        f"table {table} lacks column(s) {missing}; a release table has "
                        f"{list(_REQUIRED)} plus one column per hyperparameter")
                query = f"SELECT rowid, * FROM {quote_identifier(table)} ORDER BY rowid"
                work += [(table, algorithm, row) for row in con.execute(query)]
            except sqlite3.Error as exc:
                raise ReleaseImportError(f"table {table!r} of {db} cannot be read: {exc}") from None
    finally:
        con.close()
    return work, ignored


def import_release(
    db_path: str | Path,
    files_dir: str | Path,
    zoo: str | Path | None = None,
    *,
    skip_bad: bool = False,
    dt_target_return: float | None = None,
    overwrite: bool = False,
    progress: Callable[[int, int], None] | None = None,
    normalize: bool = True,
) -> ImportReport:
    """Convert every row of the release into a published policy.

    Args:
        db_path: the release's SQLite file.
        files_dir: folder the ``file_path`` column is relative to.
        zoo: target local zoo.
        skip_bad: import good rows and report bad ones (default: any bad row aborts, nothing
            is published).
        dt_target_return: target return for DT rows without a ``target_return`` column.
        overwrite: replace already-published ids.
        progress: called as ``progress(done, total)`` after each row.
        normalize: compute normalized scores from the references provider (False: raw
            returns only, every dataset listed in ``unnormalized``).

    Raises:
        ReleaseImportError: not an SQLite release, a table lacks a required column, two tables
            hold one algorithm, or (without ``skip_bad``) a row is bad: any failure while
            converting it (a hyperparameter that does not validate, a non-finite score, an
            unreadable ``.d3`` file, ...) becomes this error, naming the table and rowid.
        UnsafePickleError: a ``.d3`` file references code (without ``skip_bad``).
    """
    from .safe_d3 import load_d3_algo

    db = Path(db_path)
    files = Path(files_dir).resolve()
    if not db.is_file():
        raise ReleaseImportError(f"{db} does not exist")
    report = ImportReport()
    work, report.ignored_tables = _read_tables(db)

    trial_counter: dict[tuple[str, str], int] = {}
    env_cache: dict[str, dict[str, Any]] = {}
    refs_cache: dict[str, dict[str, Any] | str] = {}
    provider: ReferencesProvider | str = "not normalized (normalize=False)"
    if normalize:
        provider = find_references_provider() or (
            f"no references provider installed (entry point group {REFERENCES_GROUP})")
    prepared = []
    used: set[str] = set()
    with tempfile.TemporaryDirectory(prefix="jumpstart-import-") as tmp:
        for done, (table, algorithm, row) in enumerate(work, 1):
            try:
                entry = catalog.get(str(row["environment"]))
                key = (table, entry.dataset)
                trial = trial_counter.get(key, 0)
                trial_counter[key] = trial + 1
                hps = _hyperparameters(row, algorithm, entry.action_space)
                score = row["score"]
                if isinstance(score, bool) or not isinstance(score, (int, float)) \
                        or not math.isfinite(score):
                    raise ReleaseImportError(f"score {score!r} is not a finite number")
                d3 = (files / str(row["file_path"])).resolve()
                if not d3.is_relative_to(files):
                    raise ReleaseImportError(f"file_path {row['file_path']!r} leaves {files}")
                if not d3.is_file():
                    raise ReleaseImportError(f"file {d3} does not exist")
                algo, version = load_d3_algo(d3)
                inference = {}
                if algorithm == "dt":
                    target = hps.get("target_return", dt_target_return)
                    if target is None:
                        raise ReleaseImportError("a DT row needs a target_return column or "
                                                 "--dt-target-return")
                    inference["target_return"] = float(target)
                backend = backend_for(algorithm)
                exported = backend.export(algo, algorithm=algorithm,
                                          action_space=_action_space(entry, algo, env_cache),
                                          inference=inference)
                recipe = study_recipe(entry.domain)
                _check_observation_shape(recipe, tuple(exported.observation_shape))
                refs = _references(provider, entry.dataset, refs_cache)
                provenance = make_provenance(
                    entry.dataset, dataset_sha256=None, env_spec=None, eval_env_spec=None,
                    seed=None, trial=trial,
                    evaluation=_evaluation(float(score), refs,
                                           f"{db.name}:{table}:rowid={row['rowid']}"),
                    extra={"imported_from": {"db": db.name, "table": table, "rowid": row["rowid"],
                                             "file_path": str(row["file_path"]),
                                             "d3rlpy_version": version}})
                config = make_config(algorithm, backend.name, exported, hps,
                                     preprocessing=recipe.to_config())
                run_dir = write_run(Path(tmp) / f"{len(prepared)}", exported.tensors, config,
                                    provenance)
                prepared.append(prepare_run(run_dir, verify=False))
                used.add(entry.dataset)
            except Exception as exc:  # a hostile row must not take the others down
                reason = str(exc) if isinstance(exc, JumpStartZooError) \
                    else f"{type(exc).__name__}: {exc}"
                if not skip_bad:
                    if isinstance(exc, UnsafePickleError):
                        raise
                    raise ReleaseImportError(f"table {table}, rowid {row['rowid']}: "
                                             f"{reason}") from exc
                report.skipped.append((table, int(row["rowid"]), reason))
            if progress:
                progress(done, len(work))
        report.imported = publish_runs(prepared, zoo, overwrite=overwrite)
    for dataset in sorted(used):
        refs = refs_cache[dataset]
        if isinstance(refs, str):
            report.unnormalized[dataset] = refs
        else:
            report.normalized[dataset] = (f"r_random={refs['r_random']:.6g}, "
                                          f"r_expert={refs['r_expert']:.6g} (protocol "
                                          f"{refs.get('protocol_id', '?')})")
    return report
