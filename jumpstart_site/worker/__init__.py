"""Evaluation workers: claim a job, verify it in a sandboxed child, record what was measured.

Evaluation workers: claim a queued job, verify the submission with the harness in a sandboxed
child (resource limits, no network where the kernel allows), record only what was measured.
"""

from .loop import Worker, WorkerConfig, submission_policy_id
from .sandbox import Limits

__all__ = ["Worker", "WorkerConfig", "Limits", "submission_policy_id"]
