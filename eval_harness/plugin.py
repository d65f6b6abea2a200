"""The harness as ``jumpstart_zoo``'s evaluator plugin (entry point ``jumpstart_zoo.evaluators``).

``jumpstart-zoo train``/``sweep`` find this function through the entry point, so training is
evaluated by the harness without ``jumpstart_zoo`` importing it.
"""

from __future__ import annotations

from typing import Any

from jumpstart_zoo.policy import Policy

from .evaluate import evaluate
from .protocol import STUDY_PROTOCOL, load_protocol

__all__ = ["evaluate_for_training"]


def evaluate_for_training(policy: Policy, *, dataset: str, protocol: str | None = None) -> dict[str, Any]:
    """Evaluate a freshly trained (unpublished) policy; the provenance ``evaluation`` document.

    Args:
        policy: the in-memory policy.
        dataset: its training dataset (catalog short name).
        protocol: a protocol file, name or id (default: the study's protocol).
    """
    proto = load_protocol(protocol) if protocol else STUDY_PROTOCOL
    return evaluate(policy, proto, dataset=dataset, progress=False).evaluation_doc()
