"""The site's addresses of zoo things: every segment percent-quoted, nothing else in them."""

from __future__ import annotations

from urllib.parse import quote

__all__ = ["policy_url", "dataset_url", "algorithm_url"]


def policy_url(policy_id: str) -> str:
    """The page of a policy id (each segment percent-quoted)."""
    return "/policies/" + "/".join(quote(p, safe="") for p in policy_id.split("/"))


def dataset_url(dataset: str) -> str:
    """The page of a dataset short name."""
    return "/datasets/" + quote(dataset, safe="")


def algorithm_url(algorithm: str) -> str:
    """The page of an algorithm."""
    return "/algorithms/" + quote(algorithm, safe="")
