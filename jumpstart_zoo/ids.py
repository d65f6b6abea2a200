"""The policy-id grammar and its one parser.

A policy id is ``<algorithm>/<dataset>/<selector>[@<revision>]``, lower-case:

- ``algorithm`` is one of :data:`ALGORITHMS`;
- ``dataset`` is a short name from the dataset catalog (:mod:`jumpstart_zoo.catalog`);
- ``selector`` is ``trial-<n>`` (a trial of a sweep), ``seed-<k>`` (a seed of a fixed
  configuration), ``sub-<n>`` (submission ``n`` to a site, published once the site's harness
  run verified it) or an alias (:data:`ALIASES`) that the manifest resolves;
- ``revision`` (optional) is a revision of a Hugging Face zoo (branch, tag or commit) or a table
  version of a local zoo's Delta manifest (``0``, ``1``, ...).

Examples: ``iql/antmaze-large-play/trial-42``, ``cql/hopper-expert/seed-3``,
``bc/atari-pong/best@v1.0``.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from typing import Literal

from . import catalog
from .errors import DatasetNotFound, InvalidPolicyId, close_matches

__all__ = ["ALGORITHMS", "ALIASES", "PolicyId", "parse_policy_id", "format_policy_id"]

ALGORITHMS: tuple[str, ...] = (
    "bc", "bcp", "bcq", "cql", "dt", "iql", "rebrac", "act", "vqbet", "diffusion",
)
ALIASES: tuple[str, ...] = ("best", "p95")

_SELECTOR_RE = re.compile(r"^(?:(?P<kind>trial|seed|sub)-(?P<num>0|[1-9][0-9]*)|(?P<alias>[a-z0-9]+))$")
_REVISION_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._/-]{0,99}$")

SelectorKind = Literal["trial", "seed", "sub", "alias"]


@dataclass(frozen=True, order=True)
class PolicyId:
    """A parsed, validated policy id.

    Attributes:
        algorithm: one of :data:`ALGORITHMS`.
        dataset: a catalog short name.
        selector: ``trial-<n>``, ``seed-<k>`` or an alias.
        revision: zoo revision, or None for the default.
    """

    algorithm: str
    dataset: str
    selector: str
    revision: str | None = None

    @property
    def kind(self) -> SelectorKind:
        """``"trial"``, ``"seed"``, ``"sub"`` or ``"alias"``."""
        m = _SELECTOR_RE.match(self.selector)
        assert m is not None  # guaranteed by parse_policy_id
        return "alias" if m.group("alias") else m.group("kind")  # type: ignore[return-value]

    @property
    def number(self) -> int | None:
        """The trial, seed or submission number, or None for an alias."""
        m = _SELECTOR_RE.match(self.selector)
        return int(m.group("num")) if m and m.group("num") is not None else None

    @property
    def base(self) -> str:
        """The id without its revision."""
        return f"{self.algorithm}/{self.dataset}/{self.selector}"

    def with_selector(self, selector: str) -> PolicyId:
        """The same algorithm, dataset and revision with another selector."""
        return parse_policy_id(format_policy_id(self.algorithm, self.dataset, selector,
                                                self.revision))

    def __str__(self) -> str:
        return self.base + (f"@{self.revision}" if self.revision else "")


def format_policy_id(algorithm: str, dataset: str, selector: str, revision: str | None = None) -> str:
    """Join the parts of a policy id (no validation; see :func:`parse_policy_id`)."""
    return f"{algorithm}/{dataset}/{selector}" + (f"@{revision}" if revision else "")


def parse_policy_id(value: str | PolicyId) -> PolicyId:
    """Parse and validate a policy id.

    Args:
        value: ``<algorithm>/<dataset>/<selector>[@<revision>]`` (or an already parsed id).

    Returns:
        The parsed id.

    Raises:
        InvalidPolicyId: the string is malformed, or a part is not a valid name; the error's
            ``part`` names which, and ``choices`` the closest valid names.
    """
    if isinstance(value, PolicyId):
        return value
    if not isinstance(value, str):
        raise InvalidPolicyId(repr(value), "id", f"expected a string, got {type(value).__name__}")
    text = value.strip()
    revision: str | None = None
    if "@" in text:
        text, revision = text.split("@", 1)
        if not revision or not _REVISION_RE.match(revision):
            raise InvalidPolicyId(value, "revision",
                                  f"revision '{revision}' must be a branch, tag or commit name")
    parts = text.split("/")
    if len(parts) != 3 or not all(parts):
        raise InvalidPolicyId(
            value, "id",
            "expected '<algorithm>/<dataset>/<selector>[@<revision>]', "
            "e.g. 'iql/antmaze-large-play/trial-42'",
        )
    algorithm, dataset, selector = parts
    if algorithm != algorithm.lower() or dataset != dataset.lower() or selector != selector.lower():
        lower = format_policy_id(algorithm.lower(), dataset.lower(), selector.lower(), revision)
        raise InvalidPolicyId(value, "id", f"policy ids are lower-case: '{lower}'")
    if algorithm not in ALGORITHMS:
        near = close_matches(algorithm, ALGORITHMS)
        hint = ("did you mean " + " or ".join(f"'{c}'" for c in near) + "?") if near else \
            "valid algorithms: " + ", ".join(ALGORITHMS)
        raise InvalidPolicyId(value, "algorithm", f"unknown algorithm '{algorithm}'; {hint}",
                              near or ALGORITHMS)
    try:
        catalog.get(dataset)
    except DatasetNotFound as exc:
        raise InvalidPolicyId(value, "dataset", str(exc), exc.choices) from None
    m = _SELECTOR_RE.match(selector)
    if not m or (m.group("alias") and m.group("alias") not in ALIASES):
        near = close_matches(selector, [*ALIASES, "trial-0", "seed-0"])
        raise InvalidPolicyId(
            value, "selector",
            f"unknown selector '{selector}'; expected 'trial-<n>', 'seed-<k>', 'sub-<n>' or an "
            f"alias ({', '.join(ALIASES)})" + (f"; did you mean '{near[0]}'?" if near else ""),
            near,
        )
    return PolicyId(algorithm, dataset, selector, revision)
