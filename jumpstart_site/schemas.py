"""Response models of every ``/api`` endpoint, the error body, and the statuses each may answer.

The contribution routes' models are :mod:`jumpstart_site.contrib_schemas`. The models are the
OpenAPI document's schemas (``/openapi.json``, ``/docs``): what a route
returns is validated against its model before it is sent. Models of this site's own views
refuse unknown fields (a view that grows a key must declare it here); rows computed by the
analysis library or the contribution store allow more. Scores are normalized (0 = random,
1 = expert), returns in the environment's reward units, timestamps ISO 8601 with a time zone.
"""

from __future__ import annotations

from typing import Annotated, Any

from pydantic import BaseModel, ConfigDict, Field

__all__ = ["ErrorBody", "errors", "Timestamp", "Score", "Page", "Result", "HomeBody", "DatasetsPage",
           "DatasetBody", "AlgorithmsPage", "AlgorithmBody", "PolicyBody", "SearchBody", "AnalyzeBody",
           "SubsetBody", "RecommendBody"]

#: An ISO 8601 timestamp with its time zone.
Timestamp = Annotated[str, Field(json_schema_extra={"format": "date-time"},
                                 description="ISO 8601 with a time zone")]
Score = Annotated[float | None, Field(description="normalized score: 0 = random, 1 = expert")]


class Strict(BaseModel):
    """A model of this site's own views: an undeclared field is refused."""

    model_config = ConfigDict(extra="forbid")


class Open(BaseModel):
    """A model of rows the analysis library or the store computes: more fields pass."""

    model_config = ConfigDict(extra="allow")


# ---------------------------------------------------------------- errors
class ErrorDetail(Strict):
    """What went wrong: the exception's type and one line naming the bad value and valid choices."""

    type: str = Field(examples=["InvalidQuery"])
    message: str = Field(examples=["invalid sort 'scor': not one of its values; did you mean 'score'?"])


class ErrorBody(Strict):
    """Every error of the API: ``{"error": {"type", "message"}}``."""

    error: ErrorDetail


_WHY = {400: "Malformed request", 401: "No API token, or an unknown or revoked one "
        "(with WWW-Authenticate)", 403: "The token may not do this, or the form's CSRF check failed",
        404: "The URL names nothing this site serves (the message names close matches)",
        413: "An upload or one of its parts is over its size cap", 416: "The byte range is outside the file",
        422: "A bad or unknown query parameter, path value or body field (named, with its valid values)",
        429: "The token used its submissions for this hour (with Retry-After)",
        500: "The zoo's data failed a check (a changed or missing file): nothing was served"}


def errors(*codes: int) -> dict[int | str, dict[str, Any]]:
    """The ``responses=`` of a route: the error body for each status it may answer."""
    return {code: {"model": ErrorBody, "description": _WHY[code]} for code in codes}


# ---------------------------------------------------------------- shared pieces
class PolicyRef(Strict):
    """A policy linked from a table: its id, page and score."""

    policy_id: str
    url: str
    normalized_score: Score


class Brief(PolicyRef):
    """A policy in a dataset's table, with its hyperparameters."""

    hyperparameters: dict[str, Any]


class ScoreCI(Strict):
    """A dataset-level score with its seeded 95% bootstrap interval over trials."""

    score: float
    low: float
    high: float
    confidence: float


class LeaderboardRow(Open):
    """IQM and optimality gap of an algorithm over a group's datasets, with 95% CIs."""

    group: Any = None
    algorithm: str
    n_datasets: int
    iqm: float | None
    iqm_low: float | None
    iqm_high: float | None
    optimality_gap: float | None
    og_low: float | None
    og_high: float | None


class Flag(Open):
    """A maintainer's flag on a result (it stays listed)."""

    id: int
    reason: str
    created_at: Timestamp | None


class Result(Open):
    """A result the store holds, with its tier (``verified``, ``imported``, ``claimed``)."""

    id: int
    tier: str
    policy_id: str | None
    algorithm: str
    dataset: str
    protocol_id: str
    normalized_score: Score
    created_at: Timestamp | None
    flags: list[Flag]


# ---------------------------------------------------------------- home, datasets, algorithms
class Strongest(Strict):
    """A dataset's strongest baseline: the best policy of its first-ranked algorithm."""

    algorithm: str
    policy_id: str
    url: str
    normalized_score: Score
    dataset_score: Score


class DatasetLine(Strict):
    """A dataset of the zoo: its catalog facts, policies, ranked algorithms, strongest baseline."""

    dataset: str
    url: str
    minari_id: str
    collection: str
    expert_source: str
    action_space: str
    policies: int
    algorithms: list[str] = Field(description="ranked by dataset-level score (unscored last)")
    strongest: Strongest | None


class AlgorithmLine(Strict):
    """An algorithm of the zoo: its policies, datasets and first places."""

    algorithm: str
    url: str
    policies: int
    datasets: int
    first_places: int


class Counts(Strict):
    """How much the zoo and the site hold."""

    policies: int
    datasets: int
    algorithms: int
    evaluated_policies: int
    recorded_evaluations: int
    failed_trials: int
    site_verified_results: int


class Bootstrap(Strict):
    """How the leaderboard's intervals are computed."""

    reps: int
    confidence: float
    seed: int
    dataset_score: str


class HomeRow(LeaderboardRow):
    """A leaderboard row with the algorithm's page."""

    algorithm_url: str


class HomeBody(Strict):
    """The home page: counts, every dataset and algorithm, the leaderboard, verified results."""

    counts: Counts
    group: str
    verified: list[Result]
    datasets: list[DatasetLine]
    algorithms: list[AlgorithmLine]
    bootstrap: Bootstrap
    leaderboard: list[HomeRow]
    plot: str | None


class Page(Strict):
    """The numbers of one page of a list (:mod:`jumpstart_site.paging`)."""

    total: int = Field(description="items matching, on every page")
    page: int
    per_page: int
    pages: int = Field(description="at least 1")


class DatasetsPage(Page):
    """One page of the dataset index (by name)."""

    datasets: list[DatasetLine]


class AlgorithmsPage(Page):
    """One page of the algorithm index (by name)."""

    algorithms: list[AlgorithmLine]


class AlgorithmOnDatasetLine(Strict):
    """An algorithm on one dataset: its score there, its rank among that dataset's algorithms."""

    dataset: str
    url: str
    dataset_score: Score
    n_trials: int
    rank: int
    of: int
    policies: int
    best: PolicyRef | None


class AlgorithmBody(AlgorithmLine):
    """An algorithm's page."""

    per_dataset: list[AlgorithmOnDatasetLine]
    search_url: str


class RankingRow(Strict):
    """A row of a dataset's ranking table."""

    rank: int
    algorithm: str
    algorithm_url: str
    dataset_score: Score = Field(description="mean normalized score of the top 25% of its trials")
    score_ci: ScoreCI | None
    best: Brief | None
    p95: Brief | None
    p95_kind: str | None = Field(description="baseline (retrained, alias p95) or trial")
    n_trials: int
    policies: int


class Quantiles(Strict):
    """Min, quartiles and max of trial scores."""

    min: float
    q1: float
    median: float
    q3: float
    max: float


class Snippet(Strict):
    """How to pull (and retrain) this algorithm's baseline."""

    load: str | None
    retrain: str | None


class AlgorithmOnDataset(Strict):
    """An algorithm's details on a dataset."""

    algorithm: str
    algorithm_url: str
    policies: int
    dataset_score: Score
    n_trials: int
    trial_scores: Quantiles | None
    score_ci: ScoreCI | None
    best: Brief | None
    p95_trial: Brief | None
    p95_baseline: Brief | None
    snippet: Snippet


class DatasetBody(Strict):
    """A dataset's page: the ranking, then each algorithm in the ranking's order."""

    dataset: dict[str, Any] = Field(description="its catalog entry")
    strongest: Strongest | None
    ranking: list[RankingRow]
    algorithms: list[AlgorithmOnDataset]
    results: list[Result]
    search_url: str
    trials_plot: str | None


# ---------------------------------------------------------------- policies
class McapRef(Strict):
    """An evaluation's MCAP log: its zoo-relative name (outside the zoo: the file name alone)."""

    name: str
    inside_zoo: bool
    served: bool
    url: str | None
    reason: str


class NormalizedCI(Strict):
    """The normalized score's interval (the return interval through the references)."""

    score: float
    low: float
    high: float


class EpisodeCI(Strict):
    """A seeded 95% percentile bootstrap over an evaluation's episodes."""

    method: str
    confidence: float
    n_episodes: int
    return_mean: float
    return_low: float
    return_high: float
    normalized: NormalizedCI | None
    why: str


class TierDetail(Strict):
    """Where the policy's score comes from."""

    tier: str = Field(description="verified | imported | measured-at-publish | claimed")
    label: str
    protocol_id: str | None
    protocol_name: str | None
    log: McapRef | None


class Integrity(Strict):
    """Whether every file of the policy read back with the manifest's size and sha256."""

    ok: bool
    failed: list[str]


class PublishScore(Strict):
    """The score recorded at publish, its protocol by name, and its interval over episodes."""

    normalized_score: Score
    return_mean: float | None
    n_episodes: int | None
    protocol_id: str | None
    protocol_name: str | None
    ci: EpisodeCI | None


class FileRow(Strict):
    """A file of the policy and the result of reading it back."""

    name: str
    sha256: str
    size: int
    verified: bool
    problem: str | None
    url: str


class Video(Strict):
    """A rollout video the page plays (served with byte ranges)."""

    kind: str = Field(description="preview (the artifact's preview.mp4) or rollout (the zoo's videos/)")
    name: str
    url: str
    sha256: str | None
    selector: str | None = None
    episode: int
    seed: int | None
    return_: float | None = Field(alias="return")
    length: int | None

    model_config = ConfigDict(extra="forbid", populate_by_name=True, serialize_by_alias=True)


class Evaluation(Strict):
    """A recorded evaluation of the policy under one protocol."""

    policy_id: str
    protocol_id: str
    protocol: str = Field(description="the protocol document, JSON text")
    protocol_name: str | None
    normalized_score: Score
    return_mean: float
    return_std: float
    n_episodes: int
    returns: list[float]
    lengths: list[int]
    seeds: list[int]
    r_random: float | None
    r_expert: float | None
    env_id: str | None
    model_sha256: str | None
    steps_per_s: float | None
    created_at: Timestamp
    ci: EpisodeCI | None
    returns_plot: str | None
    mcap: McapRef | None


class PolicyBody(Strict):
    """A policy's page: verified files, tier, score with CI, videos, evaluations, card."""

    policy_id: str
    requested: str
    url: str
    dataset_url: str
    algorithm_url: str
    load: str = Field(description="the jz.load(...) lines")
    tier: str
    tier_detail: TierDetail
    site_protocol: str
    submission_id: int | None
    integrity: Integrity
    score: PublishScore
    fields: dict[str, Any]
    hyperparameters: dict[str, Any]
    config: dict[str, Any] | None = Field(description="None: config.json failed verification")
    provenance: dict[str, Any] | None
    card: str | None
    files: list[FileRow]
    videos: list[Video]
    evaluations: list[Evaluation]
    row: dict[str, Any] = Field(description="the manifest row")


# ---------------------------------------------------------------- search and analyses
class SearchRow(Strict):
    """A policy matching a search."""

    policy_id: str
    algorithm: str
    dataset: str
    collection: str
    expert_source: str
    action_space: str
    selector: str
    aliases: list[str] | None
    status: str
    normalized_score: Score
    return_mean: float | None
    return_std: float | None
    n_episodes: int | None
    protocol_id: str | None
    created_at: Timestamp | None
    url: str


class SearchBody(Page):
    """One page of matching policies."""

    query: dict[str, Any] = Field(description="the query's non-default parameters")
    rows: list[SearchRow]


class Difference(Strict):
    """A (dataset, algorithm) both the paper and this zoo score."""

    dataset: str
    algorithm: str
    paper: float
    zoo: float
    difference: float
    zoo_trials: int


class AnalyzeBody(Strict):
    """The paper's leaderboard beside the zoo's."""

    group: str
    paper_source: str
    paper_leaderboard: list[LeaderboardRow]
    zoo_leaderboard: list[LeaderboardRow]
    both: list[Difference]
    paper_rows: int
    zoo_rows: int


class SubsetRow(LeaderboardRow):
    """A subset's leaderboard row with the full suite's ranks beside."""

    rank_iqm: int
    full_rank_iqm: int
    full_iqm: float
    rank_og: int
    full_rank_og: int
    full_optimality_gap: float


class SubsetBody(Strict):
    """A subset of a suite: its leaderboard and Kendall's τ against the full suite."""

    source: str
    datasets: list[str]
    n_datasets: int
    suite_size: int
    algorithms: list[str]
    left_out: list[str]
    tau_iqm: float
    tau_og: float
    winner_iqm: str
    full_winner_iqm: str
    leaderboard: list[SubsetRow]
    plot: str


class Pick(Strict):
    """A recommended algorithm."""

    algorithm: str
    predicted_score: float | None
    confidence: float


class RecommendBody(Strict):
    """The recommender's top 3 for a dataset's features."""

    dataset: str
    method: str
    known_fraction: float
    reason: str
    fallback_below: float
    trained_on: int
    top3: list[Pick]
    features: dict[str, Any]
    source: str
