"""The public functions: ``load``, ``list_policies``, ``info``, ``publish``."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

from .ids import parse_policy_id
from .registry.registry import PolicyInfo, Registry, registry_for

if TYPE_CHECKING:
    import pandas as pd

    from .policy import Policy

__all__ = ["load", "list_policies", "info", "publish"]


def _registry(policy_id: Any, zoo: str | Path | None, revision: str | None) -> Registry:
    rev = parse_policy_id(policy_id).revision if policy_id is not None else None
    if rev and revision and rev != revision:
        from .errors import InvalidPolicyId

        raise InvalidPolicyId(str(policy_id), "revision",
                              f"the id says @{rev} but revision='{revision}' was passed")
    return registry_for(zoo, rev or revision)


def load(policy_id: str, *, zoo: str | Path | None = None, revision: str | None = None,
         device: str | None = "cpu") -> Policy:
    """Load a published policy, its files verified against the manifest's sha256.

    Args:
        policy_id: ``<algorithm>/<dataset>/<selector>[@<revision>]``, e.g.
            ``"iql/antmaze-large-play/trial-42"``; aliases (``best``, ``p95``) resolve.
        zoo: a local folder, ``hf://org/name``, or None for the default zoo
            (``$JUMPSTART_ZOO_HOME/zoo``).
        revision: revision of an ``hf://`` zoo (branch, tag, commit), or of a local zoo (a
            table version of its Delta manifest); same as ``@<revision>`` in the id.
        device: where the policy runs: ``cpu`` (default), ``cuda``, ``cuda:N`` or ``auto``
            (CUDA when available, else CPU). A policy trained on a GPU loads on a CPU.

    Returns:
        A ready :class:`~jumpstart_zoo.policy.Policy` (``act`` is batch-first numpy → numpy).

    Raises:
        InvalidPolicyId: malformed id (names the wrong part and close matches).
        PolicyNotFound: no such policy in the zoo.
        IntegrityError: a file differs from its recorded sha256; nothing is loaded.
        DeviceError: a device this machine does not have (e.g. ``cuda`` without CUDA).
    """
    return _registry(policy_id, zoo, revision).load(policy_id, device=device)


def list_policies(*, zoo: str | Path | None = None, revision: str | None = None,
                  algorithm: str | Sequence[str] | None = None,
                  dataset: str | Sequence[str] | None = None,
                  collection: str | Sequence[str] | None = None,
                  expert_source: str | Sequence[str] | None = None,
                  min_score: float | None = None, max_score: float | None = None,
                  sort: str | None = "score", ascending: bool = False, top: int | None = None,
                  columns: list[str] | None = None, protocol: str | None = None) -> pd.DataFrame:
    """Published policies as a pandas DataFrame, filtered, sorted and cut to ``top``.

    String filters take a value, an fnmatch pattern (``"antmaze-*"``) or a list. ``sort`` is
    ``score``, ``return``, ``created``, ``id``, ``trial``, ``seed`` or any manifest column
    (nulls last). ``columns=None`` gives the default columns; pass a list for others (e.g.
    ``hp.iql.expectile``). ``protocol`` (an id) takes the scores from that protocol's recorded
    re-evaluations (``jumpstart-eval batch``). ``revision`` shows the zoo as it was: a
    branch, tag or commit of an ``hf://`` zoo, a table version of a local zoo's manifest.
    """
    reg = registry_for(zoo, revision)
    return reg.list(algorithm=algorithm, dataset=dataset, collection=collection,
                    expert_source=expert_source, min_score=min_score, max_score=max_score,
                    sort=sort, ascending=ascending, top=top, columns=columns, protocol=protocol)


def info(policy_id: str, *, zoo: str | Path | None = None, revision: str | None = None) -> PolicyInfo:
    """Config, provenance, scores and files of a published policy, every file verified.

    ``config.json`` and ``provenance.json`` must verify (else IntegrityError/ArtifactError).
    Every other listed file (the weights, the card, a preview) is read too, bounded by its
    manifest size, and its sha256 checked; one that fails does not raise but is returned with
    ``verified: False`` and its ``problem`` in ``files`` (see
    :class:`~jumpstart_zoo.registry.registry.PolicyInfo`).
    """
    return _registry(policy_id, zoo, revision).info(policy_id)


def publish(run_dirs: str | Path | Sequence[str | Path], *, zoo: str | Path | None = None,
            policy_id: str | None = None, aliases: Sequence[str] = (), overwrite: bool = False,
            verify: bool = True, replace_own_trials: bool = False, with_video: bool = False,
            preview: str | Path | None = None, protocol: str | None = None) -> list[str]:
    """Publish run directories into a local zoo, atomically (all or nothing).

    Args:
        run_dirs: one run directory (model.safetensors, config.json, provenance.json) or many.
        zoo: local zoo folder (default ``$JUMPSTART_ZOO_HOME/zoo``).
        policy_id: explicit id (one run only); default ``<algo>/<dataset>/trial-<n>|seed-<k>``.
        aliases: aliases (``best``, ``p95``) this policy takes over in its algorithm/dataset.
        overwrite: replace already-published ids.
        verify: rebuild each policy through its backend before publishing.
        replace_own_trials: a run whose provenance names a sweep ``study`` may replace a row
            of that same study without ``overwrite`` (never another study's).
        with_video: render a few seconds of each policy's first protocol episode (the
            evaluation harness's renderer) and publish it as the optional ``preview.mp4``.
        preview: an MP4 file to publish as ``preview.mp4`` (one run only).
        protocol: the protocol the preview's episode comes from (default: the study's).

    Returns:
        The published ids.

    Raises:
        ArtifactError, InvalidPolicyId, PolicyExists, ManifestError: nothing is published.
    """
    from .registry.publish import prepare_run, publish_runs

    dirs = [run_dirs] if isinstance(run_dirs, (str, Path)) else list(run_dirs)
    if policy_id is not None and len(dirs) != 1:
        from .errors import InvalidPolicyId

        raise InvalidPolicyId(policy_id, "id", "an explicit policy_id needs exactly one run dir")
    if preview is not None and (len(dirs) != 1 or with_video):
        from .errors import InvalidOption

        raise InvalidOption("preview", str(preview), ["one run dir, without with_video"])
    if not with_video:
        prepared = [prepare_run(d, policy_id=policy_id, aliases=aliases, verify=verify,
                                preview=preview) for d in dirs]
        return publish_runs(prepared, zoo, overwrite=overwrite,
                            replace_own_trials=replace_own_trials)
    import tempfile

    from .registry.previews import render_run_preview

    with tempfile.TemporaryDirectory(prefix="jumpstart-previews-") as tmp:
        prepared = []
        for i, d in enumerate(dirs):
            clip = render_run_preview(d, Path(tmp) / f"{i}.mp4", protocol=protocol)
            prepared.append(prepare_run(d, policy_id=policy_id, aliases=aliases, verify=verify,
                                        preview=clip))
        return publish_runs(prepared, zoo, overwrite=overwrite,
                            replace_own_trials=replace_own_trials)
