"""JumpStart Zoo: audited offline-RL and imitation-learning baselines, loadable by id.

>>> import jumpstart_zoo as jz
>>> policy = jz.load("iql/antmaze-large-play/trial-42")      # doctest: +SKIP
>>> actions = policy.act(obs_batch)                           # doctest: +SKIP

Heavy dependencies (torch, d3rlpy) are imported only when a policy is built.
"""

from __future__ import annotations

from .api import info, list_policies, load, publish
from .errors import (
    IntegrityError,
    InvalidPolicyId,
    JumpStartZooError,
    PolicyExists,
    PolicyNotFound,
)
from .ids import PolicyId, parse_policy_id
from .registry.registry import PolicyInfo, Registry

__version__ = "0.1.0"

__all__ = [
    "__version__",
    "load",
    "list_policies",
    "info",
    "publish",
    "Registry",
    "PolicyInfo",
    "PolicyId",
    "parse_policy_id",
    "JumpStartZooError",
    "InvalidPolicyId",
    "PolicyNotFound",
    "IntegrityError",
    "PolicyExists",
]
