"""The evaluation harness: rebuild the dataset's env, evaluate under a protocol, audit the log.

Exact env reconstruction, protocol-driven vectorized evaluation, the study's normalized score,
and MCAP audit logs.

>>> from eval_harness import evaluate, Protocol
>>> result = evaluate("iql/antmaze-large-play/trial-42", Protocol(episodes=100, seed=0),
...                   mcap_path="audit/iql-42.mcap")                  # doctest: +SKIP
>>> result.normalized_score, result.returns                          # doctest: +SKIP

Depends on ``jumpstart_zoo``; ``jumpstart_zoo`` never imports this package.
"""

from __future__ import annotations

from .errors import AuditError, EnvMismatchError, McapFormatError, ProtocolError
from .evaluate import EvalResult, evaluate
from .protocol import LEGACY_STUDY_PROTOCOL, STUDY_PROTOCOL, Protocol, load_protocol, save_protocol

__all__ = ["evaluate", "EvalResult", "Protocol", "STUDY_PROTOCOL", "LEGACY_STUDY_PROTOCOL", "load_protocol",
           "save_protocol",
           "ProtocolError", "EnvMismatchError", "AuditError", "McapFormatError"]
