"""The evaluations-table row of one result: what every executor records for a policy.

One function, imported by the local batch (:mod:`.batch`), the Ray tasks (:mod:`.ray_batch`)
and the site's worker, so that each records the same columns (the table's schema is
:mod:`jumpstart_zoo.manifest.evaluations`).
"""

from __future__ import annotations

import json
from typing import Any

from .evaluate import EvalResult

__all__ = ["result_row"]


def result_row(result: EvalResult) -> dict[str, Any]:
    """The evaluations-table row of a result (per-episode lists in episode order, scores as floats)."""
    return {"policy_id": result.policy_id, "protocol_id": result.protocol_id,
            "protocol": json.dumps(result.protocol.to_dict(), sort_keys=True),
            "normalized_score": result.normalized_score, "return_mean": result.return_mean,
            "return_std": result.return_std, "n_episodes": len(result.returns),
            "returns": result.returns, "lengths": result.lengths, "seeds": result.seeds,
            "r_random": result.r_random, "r_expert": result.r_expert, "env_id": result.env_id,
            "model_sha256": result.weights_sha256.get("model.safetensors"),
            "mcap_path": result.mcap_path, "steps_per_s": result.steps_per_s}
