"""The harness as ``jumpstart_zoo``'s plugins, found by entry point.

- ``jumpstart_zoo.evaluators`` → :func:`evaluate_for_training`: ``jumpstart-zoo train``/``sweep``
  evaluate runs through it, so training is evaluated by the harness without ``jumpstart_zoo``
  importing it.
- ``jumpstart_zoo.references`` → :func:`references_for_import`: ``import-jumpstart`` normalizes
  the study's reported raw returns with this harness's references.
"""

from __future__ import annotations

from typing import Any

from jumpstart_zoo.policy import Policy

from .evaluate import evaluate
from .protocol import STUDY_PROTOCOL, load_protocol

__all__ = ["evaluate_for_training", "references_for_import"]


def evaluate_for_training(policy: Policy, *, dataset: str, protocol: str | None = None) -> dict[str, Any]:
    """Evaluate a freshly trained (unpublished) policy; the provenance ``evaluation`` document.

    Args:
        policy: the in-memory policy.
        dataset: its training dataset (catalog short name).
        protocol: a protocol file, name or id (default: the study's protocol).
    """
    proto = load_protocol(protocol) if protocol else STUDY_PROTOCOL
    return evaluate(policy, proto, dataset=dataset, progress=False).evaluation_doc()


def references_for_import(dataset: str) -> dict[str, Any]:
    """The references of a locally available dataset under the study's protocol.

    The same (cached) references :func:`~eval_harness.evaluate.evaluate` scores with: 100 seeded
    random-policy episodes in the collection env (seconds for the demo envs; computed once and
    kept in ``$JUMPSTART_ZOO_HOME/references.json``) and the dataset's mean episode return, or
    the protocol's expert override (the 8 PointMaze datasets).

    Args:
        dataset: catalog short name or Minari id.

    Returns:
        ``{"r_random", "r_expert"}`` (undiscounted returns), the ``protocol_id`` they were
        computed under, ``dataset_sha256``, ``env_id``, ``max_episode_steps``, ``method`` and
        ``expert_reference`` (``"override"`` or ``"dataset_mean"``).

    Raises:
        DatasetNotFound: not in the catalog. FileNotFoundError: not available locally.
        EnvMismatchError, UnsafeEnvSpecError: its env cannot be rebuilt here.
    """
    import logging

    from jumpstart_zoo import catalog
    from jumpstart_zoo.datasets.minari_io import content_sha256, load_dataset

    from .envs import env_info
    from .references import get_references, with_expert_override

    ds = load_dataset(dataset)
    # No version-mismatch warning here: it belongs to evaluation results, which record it, and
    # the importer's CLI keeps its one-line errors.
    logger = logging.getLogger("eval_harness")
    level = logger.level
    logger.setLevel(logging.ERROR)
    try:
        info = env_info(dataset, STUDY_PROTOCOL, ds)
    finally:
        logger.setLevel(level)
    refs = with_expert_override(get_references(info, ds, content_sha256(ds)),
                                STUDY_PROTOCOL.expert_overrides, catalog.get(dataset).minari_id)
    return {"r_random": refs.r_random, "r_expert": refs.r_expert,
            "protocol_id": STUDY_PROTOCOL.id, "dataset_sha256": refs.dataset_sha256,
            "env_id": info.env_id, "max_episode_steps": info.max_episode_steps,
            "method": refs.method, "expert_reference": refs.expert_reference}
