"""Import the JumpStart release (``all_results.db`` + ``.d3`` files) into a zoo.

The study's SQLite file has one table per algorithm (``IQL``, ``ReBRAC``, ``BC``, ...) with
columns ``environment`` (the dataset: a Minari id or a catalog short name), ``score`` (the
trial's **raw mean return** over the study's 100 evaluation episodes: the study's tuner reports
the trainer's raw return and nothing normalizes it), ``file_path`` (the ``.d3`` file, relative
to the files folder) and one column per hyperparameter. Each row becomes
``<algorithm>/<dataset>/trial-<n>``, with ``n`` the row's position among that table's rows for
that dataset in ``rowid`` order. Weights are re-saved as safetensors (through the d3rlpy
backend's export), hyperparameters and the score go into config.json/provenance.json and the
manifest (:mod:`.convert_row`).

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

An import is two passes over the SQLite file, streamed row by row (nothing holds the release):

1. **Plan**, opening no ``.d3`` file: every row's dataset, trial number, id, hyperparameters
   (those of the study's search space, ``manifests/search_spaces.json``, validated by
   :func:`~jumpstart_zoo.train.hyperparameters.validate`; other columns such as
   ``target_return`` kept as they are) and score are checked, every id already in the zoo is
   classified, and the file of every row still to convert is checked to exist inside the files
   folder. Without ``skip_bad`` a bad row stops the import here, before anything is
   published; an id the zoo holds from anything but this release row raises ``PolicyExists``
   here unless ``overwrite``.
2. **Convert and publish in batches**: every ``batch_size`` converted rows are published as one
   manifest commit (:func:`~jumpstart_zoo.registry.publish.publish_runs`) and their temporary
   run folders deleted, so memory and temporary disk are bounded by one batch, not the release.
   A row whose ``.d3`` file fails (unreadable, hostile, weights that do not fit) stops the import
   without ``skip_bad``: the batches before it stay published.

**Resume**: ids are deterministic, so a rerun of an interrupted (killed, failed) import skips
every row the zoo already holds *from that same release row* without its ``.d3`` file (not
opened, not even needed: :attr:`ImportReport.already_imported`), and duplicates nothing.
"The same release row" is checked from the manifest (protocol :data:`RELEASE_PROTOCOL_ID`,
``return_mean`` equal to the row's score, the same hyperparameters) and then from the policy's
provenance, verified against the manifest's sha256 (``imported_from``: the same database file
name, table, rowid and ``file_path``). Any other id already in the zoo raises ``PolicyExists``
before anything is published, unless ``overwrite``.

With ``skip_bad=True`` bad rows (unreadable or hostile ``.d3`` files, hyperparameters that do
not validate, unknown datasets, ...) are reported and the rest imported. Table names are quoted
as SQL identifiers, so any name is read safely.
"""

from __future__ import annotations

import json
import re
import shutil
import sqlite3
import tempfile
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ..errors import JumpStartZooError, PolicyExists, ReleaseImportError, UnsafePickleError
from ..ids import ALGORITHMS
from ..registry.publish import PreparedRun, prepare_run, publish_runs
from ..registry.registry import Registry
from .convert_row import (
    REFERENCES_GROUP,
    RELEASE_PROTOCOL_ID,
    REQUIRED_COLUMNS,
    STUDY_EVAL_EPISODES,
    Converter,
    ReferencesProvider,
    RowPlan,
    check_file,
    convert_row,
    find_references_provider,
    plan_row,
)

__all__ = ["RELEASE_PROTOCOL_ID", "REFERENCES_GROUP", "STUDY_EVAL_EPISODES", "DEFAULT_BATCH_SIZE",
           "ImportReport", "table_algorithm", "quote_identifier", "find_references_provider",
           "import_release"]

#: Converted rows per manifest commit.
DEFAULT_BATCH_SIZE = 256
_TABLE_ALIASES = {"decisiontransformer": "dt", "vqbet": "vqbet", "diffusionpolicy": "diffusion"}


@dataclass
class ImportReport:
    """What an import did.

    Attributes:
        imported: policy ids published by this import (release order).
        already_imported: ids skipped because the zoo already holds them from the same
            release row (an earlier, interrupted or complete, import); their ``.d3`` files
            were not read.
        skipped: ``(table, rowid, reason)`` of rows not imported (``skip_bad=True`` only).
        ignored_tables: tables that are not algorithm tables.
        normalized: ``{dataset: references used}`` for datasets whose rows got a normalized score.
        unnormalized: ``{dataset: why}`` for datasets whose rows keep only the raw reported
            return (``normalized_score`` null), e.g. the dataset is not available locally.
        commits: manifest commits made (one per published batch).
    """

    imported: list[str] = field(default_factory=list)
    already_imported: list[str] = field(default_factory=list)
    skipped: list[tuple[str, int, str]] = field(default_factory=list)
    ignored_tables: list[str] = field(default_factory=list)
    normalized: dict[str, str] = field(default_factory=dict)
    unnormalized: dict[str, str] = field(default_factory=dict)
    commits: int = 0


def table_algorithm(table: str) -> str | None:
    """Study algorithm of a release table name (``ReBRAC`` → ``rebrac``, ``VQ-BeT`` → ``vqbet``)."""
    key = re.sub(r"[^a-z0-9]", "", table.lower())
    key = _TABLE_ALIASES.get(key, key)
    return key if key in ALGORITHMS else None


def quote_identifier(name: str) -> str:
    """``name`` as an SQLite identifier: in double quotes, inner double quotes doubled."""
    return '"' + name.replace('"', '""') + '"'


class _Release:
    """The release's SQLite file, open read-only: its algorithm tables, rows streamed."""

    def __init__(self, db: Path):
        self.db = db
        try:
            self.con = sqlite3.connect(db.resolve().as_uri() + "?mode=ro", uri=True)
        except sqlite3.Error as exc:
            raise ReleaseImportError(f"{db} cannot be opened as an SQLite database: {exc}") from None
        self.con.row_factory = sqlite3.Row
        try:
            self.tables, self.ignored = self._tables()
        except BaseException:
            self.con.close()
            raise

    def _tables(self) -> tuple[list[tuple[str, str]], list[str]]:
        """``([(table, algorithm)], ignored tables)``, checked.

        Raises:
            ReleaseImportError: not an SQLite file, a table without a required column, two
                tables of one algorithm, or a table SQLite cannot read.
        """
        try:
            names = [r[0] for r in self.con.execute(
                "SELECT name FROM sqlite_master WHERE type='table'")]
        except sqlite3.DatabaseError as exc:
            raise ReleaseImportError(f"{self.db} is not an SQLite database: {exc}") from None
        tables: list[tuple[str, str]] = []
        ignored: list[str] = []
        owner: dict[str, str] = {}
        for table in sorted(names):
            algorithm = table_algorithm(table)
            if algorithm is None:
                ignored.append(table)
                continue
            if algorithm in owner:
                raise ReleaseImportError(f"tables {owner[algorithm]!r} and {table!r} both hold "
                                         f"algorithm {algorithm}; a release has one table each")
            owner[algorithm] = table
            try:
                cols = [r[0] for r in self.con.execute(
                    "SELECT name FROM pragma_table_info(?)", (table,))]
            except sqlite3.Error as exc:
                raise ReleaseImportError(f"table {table!r} of {self.db} cannot be read: "
                                         f"{exc}") from None
            missing = [c for c in REQUIRED_COLUMNS if c not in cols]
            if missing:
                raise ReleaseImportError(
                    f"table {table} lacks column(s) {missing}; a release table has "
                    f"{list(REQUIRED_COLUMNS)} plus one column per hyperparameter")
            tables.append((table, algorithm))
        return tables, ignored

    def rows(self) -> Iterator[tuple[str, str, sqlite3.Row]]:
        """``(table, algorithm, row)`` of every algorithm table, ``rowid`` order, streamed.

        Raises:
            ReleaseImportError: SQLite fails to read a table (a corrupt page, ...).
        """
        for table, algorithm in self.tables:
            query = f"SELECT rowid, * FROM {quote_identifier(table)} ORDER BY rowid"
            try:
                cursor = self.con.execute(query)
                while True:
                    row = cursor.fetchone()
                    if row is None:
                        break
                    yield table, algorithm, row
            except sqlite3.Error as exc:
                raise ReleaseImportError(f"table {table!r} of {self.db} cannot be read: "
                                         f"{exc}") from None

    def close(self) -> None:
        self.con.close()


def _row_error(exc: Exception, table: str, rowid: Any) -> Exception:
    """The error a bad row raises without ``skip_bad``.

    Hostile pickles as they are, the rest as a ReleaseImportError naming the table and rowid.
    """
    if isinstance(exc, UnsafePickleError):
        return exc
    return ReleaseImportError(f"table {table}, rowid {rowid}: {_reason(exc)}")


def _reason(exc: Exception) -> str:
    return str(exc) if isinstance(exc, JumpStartZooError) else f"{type(exc).__name__}: {exc}"


class _Zoo:
    """The target zoo's ids, read once, and whether one came from a given release row."""

    def __init__(self, zoo: str | Path | None, db_name: str):
        self.registry = Registry(zoo)
        self.db_name = db_name
        table = self.registry.manifest()
        cols = table.select(["policy_id", "status", "protocol_id", "return_mean",
                             "hyperparameters"]).to_pydict()
        self.rows: dict[str, tuple[Any, ...]] = {
            pid: (status, proto, ret, hps) for pid, status, proto, ret, hps in zip(
                cols["policy_id"], cols["status"], cols["protocol_id"], cols["return_mean"],
                cols["hyperparameters"], strict=True)}

    def from_row(self, plan: RowPlan) -> bool:
        """Whether the zoo's ``plan.policy_id`` was imported from this very release row.

        First from the manifest (published, protocol, score, hyperparameters), then from the
        policy's provenance, read and verified against the manifest's sha256: its
        ``imported_from`` must name the same database file, table, rowid and ``file_path``.

        Raises:
            IntegrityError, ArtifactError: the zoo's copy of that policy is damaged.
        """
        status, proto, ret, hps = self.rows[plan.policy_id]
        if status != "published" or proto != RELEASE_PROTOCOL_ID or ret != plan.score:
            return False
        try:
            if json.loads(hps) != json.loads(json.dumps(plan.hyperparameters)):
                return False
        except (TypeError, ValueError):
            return False
        extra = self.registry.info(plan.policy_id).provenance.get("extra") or {}
        src = extra.get("imported_from") if isinstance(extra, dict) else None
        want = {"db": self.db_name, "table": plan.table, "rowid": plan.rowid,
                "file_path": plan.file_path}
        return isinstance(src, dict) and {k: src.get(k) for k in want} == want


def _plan(release: _Release, files: Path, zoo: _Zoo, *, skip_bad: bool, overwrite: bool,
          resume: bool) -> tuple[int, set[str]]:
    """Pass 1: ``(rows in the release, ids already imported from their own row)``.

    Raises:
        ReleaseImportError, UnsafePickleError: a bad row (without ``skip_bad``).
        PolicyExists: an id the zoo holds from something else (without ``overwrite``).
    """
    counter: dict[tuple[str, str], int] = {}
    done: set[str] = set()
    n = 0
    for table, algorithm, row in release.rows():
        n += 1
        try:
            plan = plan_row(table, algorithm, row, files, counter)
        except Exception as exc:  # a hostile row must not take the others down
            if skip_bad:
                continue
            raise _row_error(exc, table, row["rowid"]) from exc
        if plan.policy_id in zoo.rows:
            if resume and zoo.from_row(plan):
                done.add(plan.policy_id)
                continue
            if not overwrite:
                why = ("resume is off" if not resume else
                       f"the zoo's row was not imported from {release.db.name}, table {table}, "
                       f"rowid {plan.rowid}")
                raise PolicyExists(plan.policy_id, zoo.registry.url,
                                   f"{why}: pass overwrite=True (CLI: --overwrite) to replace it")
        try:
            check_file(plan, files)
        except Exception as exc:
            if not skip_bad:
                raise _row_error(exc, table, row["rowid"]) from exc
    return n, done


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
    batch_size: int = DEFAULT_BATCH_SIZE,
    resume: bool = True,
    on_commit: Callable[[ImportReport], None] | None = None,
) -> ImportReport:
    """Convert every row of the release into a published policy, a batch per manifest commit.

    Args:
        db_path: the release's SQLite file.
        files_dir: folder the ``file_path`` column is relative to.
        zoo: target local zoo.
        skip_bad: import good rows and report bad ones (default: a bad row aborts; one found
            before any ``.d3`` file is read aborts before anything is published).
        dt_target_return: target return for DT rows without a ``target_return`` column.
        overwrite: replace already-published ids that did not come from their release row.
        progress: called as ``progress(done, total)`` after each row (after its batch's commit
            when it completed one).
        normalize: compute normalized scores from the references provider (False: raw
            returns only, every dataset listed in ``unnormalized``).
        batch_size: converted rows per manifest commit (≥ 1); at most this many run folders
            are held in the temporary folder at once.
        resume: skip rows the zoo already holds from the same release row (False: convert
            them again; their ids then need ``overwrite``).
        on_commit: called with the report so far after each batch's commit.

    Raises:
        ReleaseImportError: not an SQLite release, a table lacks a required column, two tables
            hold one algorithm, or (without ``skip_bad``) a row is bad: any failure while
            converting it (a hyperparameter that does not validate, a non-finite score, an
            unreadable ``.d3`` file, ...) becomes this error, naming the table and rowid.
        UnsafePickleError: a ``.d3`` file references code (without ``skip_bad``).
        PolicyExists: an id the zoo holds from something else than its release row
            (without ``overwrite``); raised before anything is published.
    """
    if isinstance(batch_size, bool) or not isinstance(batch_size, int) or batch_size < 1:
        raise ReleaseImportError(f"batch_size must be a whole number ≥ 1, not {batch_size!r}")
    db = Path(db_path)
    files = Path(files_dir).resolve()
    if not db.is_file():
        raise ReleaseImportError(f"{db} does not exist")
    release = _Release(db)
    try:
        report = ImportReport(ignored_tables=list(release.ignored))
        target = _Zoo(zoo, db.name)
        total, done_ids = _plan(release, files, target, skip_bad=skip_bad, overwrite=overwrite,
                                resume=resume)
        provider: ReferencesProvider | str = "not normalized (normalize=False)"
        if normalize:
            provider = find_references_provider() or (
                f"no references provider installed (entry point group {REFERENCES_GROUP})")
        conv = Converter(db_name=db.name, provider=provider, dt_target_return=dt_target_return)
        used = _convert_and_publish(release, files, zoo, conv, done_ids, report, total,
                                    skip_bad=skip_bad, overwrite=overwrite, batch_size=batch_size,
                                    progress=progress, on_commit=on_commit)
    finally:
        release.close()
    for dataset in sorted(used):
        refs = conv.refs(dataset)
        if isinstance(refs, str):
            report.unnormalized[dataset] = refs
        else:
            report.normalized[dataset] = (f"r_random={refs['r_random']:.6g}, "
                                          f"r_expert={refs['r_expert']:.6g} (protocol "
                                          f"{refs.get('protocol_id', '?')})")
    return report


def _convert_and_publish(release: _Release, files: Path, zoo: str | Path | None, conv: Converter,
                         done_ids: set[str], report: ImportReport, total: int, *, skip_bad: bool,
                         overwrite: bool, batch_size: int,
                         progress: Callable[[int, int], None] | None,
                         on_commit: Callable[[ImportReport], None] | None) -> set[str]:
    """Pass 2: convert the rows not yet imported, publishing every ``batch_size``.

    Returns the datasets of the converted rows.
    """
    counter: dict[tuple[str, str], int] = {}
    used: set[str] = set()
    batch: list[PreparedRun] = []

    def flush() -> None:
        try:
            report.imported += publish_runs(batch, zoo, overwrite=overwrite)
            report.commits += 1
        finally:
            for run in batch:
                shutil.rmtree(run.source, ignore_errors=True)
            batch.clear()
        if on_commit:
            on_commit(report)

    with tempfile.TemporaryDirectory(prefix="jumpstart-import-") as tmp:
        for done, (table, algorithm, row) in enumerate(release.rows(), 1):
            try:
                plan = plan_row(table, algorithm, row, files, counter)
                if plan.policy_id in done_ids:
                    report.already_imported.append(plan.policy_id)
                else:
                    run_dir = convert_row(plan, conv, files, Path(tmp) / str(done))
                    batch.append(prepare_run(run_dir, verify=False))
                    used.add(plan.entry.dataset)
            except Exception as exc:  # a hostile row must not take the others down
                if not skip_bad:
                    raise _row_error(exc, table, row["rowid"]) from exc
                report.skipped.append((table, int(row["rowid"]), _reason(exc)))
            if len(batch) >= batch_size:
                flush()
            if progress:
                progress(done, total)
        if batch:
            flush()
    return used
