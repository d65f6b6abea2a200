"""One release row → one run folder: the checks that need no ``.d3`` file, then the conversion.

:func:`plan_row` does everything about a row that is cheap (its dataset, trial number and
policy id, its hyperparameters against the study's search space, its score, where its ``.d3``
file is) and reads no ``.d3`` file; :func:`convert_row` then loads the ``.d3`` file safely
(:func:`~.safe_d3.load_d3_algo`), exports the weights through the d3rlpy backend, scores the
row and writes its run folder. :mod:`.release` runs the first over the whole release before it
publishes anything and the second batch by batch.
"""

from __future__ import annotations

import math
import sqlite3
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
from ..errors import JumpStartZooError, ReleaseImportError
from ..ids import format_policy_id
from ..preprocessing import STUDY_ATARI_SIZE, STUDY_ATARI_STACK, Study, study_recipe
from ..train.hyperparameters import validate

__all__ = ["RELEASE_PROTOCOL_ID", "REFERENCES_GROUP", "STUDY_EVAL_EPISODES", "REQUIRED_COLUMNS",
           "RowPlan", "Converter", "find_references_provider", "plan_row", "check_file",
           "convert_row"]

#: Protocol id recorded for scores taken from the release (not re-evaluated here).
RELEASE_PROTOCOL_ID = "jumpstart-release-db"
#: Entry-point group of references providers: ``provider(dataset) -> {"r_random", "r_expert", ...}``.
REFERENCES_GROUP = "jumpstart_zoo.references"
#: Episodes behind each release score (the study's evaluation: the first 100 to finish).
STUDY_EVAL_EPISODES = 100
#: Columns every algorithm table has.
REQUIRED_COLUMNS = ("environment", "score", "file_path")
ReferencesProvider = Callable[[str], Mapping[str, Any]]


def find_references_provider(name: str | None = None) -> ReferencesProvider | None:
    """The installed references provider (``name`` or the first of :data:`REFERENCES_GROUP`)."""
    for ep in entry_points(group=REFERENCES_GROUP):
        if name is None or ep.name == name:
            return ep.load()
    return None


@dataclass(frozen=True)
class RowPlan:
    """A release row that passed every check that reads no ``.d3`` file.

    Attributes:
        table, algorithm, rowid: where it is in the release.
        entry: its dataset's catalog entry.
        trial: its position among its table's rows of that dataset (``rowid`` order).
        policy_id: ``<algorithm>/<dataset>/trial-<trial>``.
        hyperparameters: its hyperparameter columns, the search space's validated.
        score: the release's reported raw mean return.
        file_path: the ``file_path`` column as written; ``d3``: that path under the files
            folder (not yet checked: :func:`check_file`).
    """

    table: str
    algorithm: str
    rowid: int
    entry: catalog.DatasetEntry
    trial: int
    policy_id: str
    hyperparameters: dict[str, Any]
    score: float
    file_path: str
    d3: Path


def _hyperparameters(row: sqlite3.Row, algorithm: str, action_kind: str) -> dict[str, Any]:
    """The row's hyperparameter columns; those of the study's search space validated.

    Raises:
        HyperparameterError: a search-space value of the wrong type or out of range.
        UnknownAlgorithm: the study has no search space for this algorithm and action kind.
        ReleaseImportError: a column holds a BLOB (not a JSON value).
    """
    raw = {k: row[k] for k in row.keys()
           if k not in (*REQUIRED_COLUMNS, "rowid") and row[k] is not None}
    for k, v in raw.items():
        if not isinstance(v, (int, float, str)):
            raise ReleaseImportError(f"column {k!r} holds a {type(v).__name__}, not a number "
                                     "or text")
    space = {p["name"] for p in search_spaces.params(algorithm, action_kind)}
    clean = validate(algorithm, action_kind, {k: v for k, v in raw.items() if k in space})
    return {k: clean.get(k, v) for k, v in raw.items()}


def plan_row(table: str, algorithm: str, row: sqlite3.Row, files: Path,
             trial_counter: dict[tuple[str, str], int]) -> RowPlan:
    """Check a row without touching its ``.d3`` file; number it (``trial_counter`` is updated).

    Where the file is, is checked by :func:`check_file`, only for rows to convert (a row
    already imported needs no file).

    The trial number is taken as soon as the dataset is known, so a row that fails a later
    check still holds its number: the ids of the other rows do not depend on which rows are bad.

    Raises:
        UnknownDataset, HyperparameterError, UnknownAlgorithm: from the catalog and the search
            space.
        ReleaseImportError: a non-finite score, a BLOB column.
    """
    entry = catalog.get(str(row["environment"]))
    key = (table, entry.dataset)
    trial = trial_counter.get(key, 0)
    trial_counter[key] = trial + 1
    hps = _hyperparameters(row, algorithm, entry.action_space)
    score = row["score"]
    if isinstance(score, bool) or not isinstance(score, (int, float)) or not math.isfinite(score):
        raise ReleaseImportError(f"score {score!r} is not a finite number")
    return RowPlan(table=table, algorithm=algorithm, rowid=int(row["rowid"]), entry=entry,
                   trial=trial, policy_id=format_policy_id(algorithm, entry.dataset, f"trial-{trial}"),
                   hyperparameters=hps, score=float(score), file_path=str(row["file_path"]),
                   d3=files / str(row["file_path"]))


def check_file(plan: RowPlan, files: Path) -> Path:
    """The row's ``.d3`` file, resolved: inside ``files`` and a file (nothing read).

    Raises:
        ReleaseImportError: ``file_path`` leaves ``files`` or names no file.
    """
    d3 = plan.d3.resolve()
    if not d3.is_relative_to(files):
        raise ReleaseImportError(f"file_path {plan.file_path!r} leaves {files}")
    if not d3.is_file():
        raise ReleaseImportError(f"file {d3} does not exist")
    return d3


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


@dataclass
class Converter:
    """What converting rows shares: the release's name, the references provider and caches.

    ``provider`` is the references provider, or the reason there is none (then every row keeps
    only its raw return). ``references`` caches each dataset's references (or why there are
    none), fetched once per dataset per import.
    """

    db_name: str
    provider: ReferencesProvider | str
    dt_target_return: float | None = None
    references: dict[str, dict[str, Any] | str] = field(default_factory=dict)
    action_spaces: dict[str, dict[str, Any]] = field(default_factory=dict)

    def refs(self, dataset: str) -> dict[str, Any] | str:
        """A dataset's references (``r_random``, ``r_expert``, ...) or why there are none.

        Any failure of the provider (not local: FileNotFoundError; an env that cannot be
        rebuilt) becomes the reason: the raw return is imported regardless, unnormalized.
        """
        if dataset in self.references:
            return self.references[dataset]
        out: dict[str, Any] | str
        if isinstance(self.provider, str):
            out = self.provider
        else:
            try:
                got = dict(self.provider(dataset))
                lo, hi = got.get("r_random"), got.get("r_expert")
                if not all(isinstance(v, (int, float)) and not isinstance(v, bool)
                           and math.isfinite(v) for v in (lo, hi)):
                    out = f"the references provider returned r_random={lo!r}, r_expert={hi!r}"
                elif hi == lo:
                    out = f"degenerate references: r_random = r_expert = {lo!r}"
                else:
                    out = got
            except Exception as exc:  # not local, env not rebuildable, ...: keep the raw return
                reason = str(exc) if isinstance(exc, JumpStartZooError) \
                    else f"{type(exc).__name__}: {exc}"
                out = f"references unavailable: {reason}"
        self.references[dataset] = out
        return out

    def action_space(self, entry: catalog.DatasetEntry, algo: Any) -> dict[str, Any]:
        """The action-space document of a dataset's env (Box bounds need the real env)."""
        if entry.action_space == "discrete":
            return {"type": "discrete", "n": int(algo.impl.action_size)}
        if entry.env_id not in self.action_spaces:
            import gymnasium as gym

            from ..env_packages import register_env_packages

            register_env_packages()
            try:
                env = gym.make(entry.env_id)
            except Exception as exc:
                raise ReleaseImportError(f"cannot build env {entry.env_id} of {entry.dataset} "
                                         f"to read its action bounds: {exc}") from None
            self.action_spaces[entry.env_id] = action_space_doc(env.action_space)
            env.close()
        return self.action_spaces[entry.env_id]


def convert_row(plan: RowPlan, conv: Converter, files: Path, out: Path) -> Path:
    """Load the row's ``.d3`` file safely and write its run folder at ``out``.

    Raises:
        UnsafePickleError: the ``.d3`` file references code.
        ArtifactError: a ``.d3`` file that is not d3rlpy's, over a cap, or whose weights do not
            fit its config.
        ReleaseImportError: the file is missing or outside ``files``, a DT row without a
            target return, an observation shape the study's
            recipe cannot produce, an env that cannot be built.
    """
    from .safe_d3 import load_d3_algo

    algo, version = load_d3_algo(check_file(plan, files))
    inference = {}
    if plan.algorithm == "dt":
        target = plan.hyperparameters.get("target_return", conv.dt_target_return)
        if target is None:
            raise ReleaseImportError("a DT row needs a target_return column or --dt-target-return")
        inference["target_return"] = float(target)
    backend = backend_for(plan.algorithm)
    exported = backend.export(algo, algorithm=plan.algorithm,
                              action_space=conv.action_space(plan.entry, algo), inference=inference)
    recipe = study_recipe(plan.entry.domain)
    _check_observation_shape(recipe, tuple(exported.observation_shape))
    refs = conv.refs(plan.entry.dataset)
    source = f"{conv.db_name}:{plan.table}:rowid={plan.rowid}"
    provenance = make_provenance(
        plan.entry.dataset, dataset_sha256=None, env_spec=None, eval_env_spec=None, seed=None,
        trial=plan.trial, evaluation=_evaluation(plan.score, refs, source),
        extra={"imported_from": {"db": conv.db_name, "table": plan.table, "rowid": plan.rowid,
                                 "file_path": plan.file_path, "d3rlpy_version": version}})
    config = make_config(plan.algorithm, backend.name, exported, plan.hyperparameters,
                         preprocessing=recipe.to_config())
    return write_run(out, exported.tensors, config, provenance)
