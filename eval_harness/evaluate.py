"""``evaluate``: rebuild the dataset's env, run the protocol's episodes, score, log to MCAP."""

from __future__ import annotations

import datetime as dt
import json
import os
import platform
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from jumpstart_zoo import catalog
from jumpstart_zoo.errors import SpaceMismatchError
from jumpstart_zoo.policy import Policy
from jumpstart_zoo.preprocessing import recipe_from_config
from jumpstart_zoo.versions import library_versions

from .envs import EnvInfo, env_info, make_env_fn
from .mcap_log import McapLogger
from .protocol import Protocol
from .references import get_references, normalized_score, with_expert_reference
from .runner import run_episodes
from .scoring import minari_score, rerun

__all__ = ["EvalResult", "evaluate", "check_spaces"]


@dataclass
class EvalResult:
    """The outcome of one evaluation, per episode.

    Attributes:
        policy_id: the evaluated policy (None for an unpublished in-memory policy).
        dataset: catalog short name of its training data.
        protocol: the protocol.
        returns: ``(episodes,)`` per-episode undiscounted returns: in episode order
            (``seeded-fixed``) or in the order they finished (``first-to-finish``).
        lengths: per-episode lengths (steps).
        seeds: per-episode reset seeds (``base seed + episode index``).
        terminated: per-episode: ended by termination (else truncation).
        return_mean: mean of ``returns``.
        return_std: population std of ``returns``.
        normalized_score: the study's ``(R − R_random) / (R_expert − R_random)``; None when
            ``R_expert`` belongs to another time limit (``normalized_score_missing`` says why).
        r_random: mean return of 100 seeded random-policy episodes in this env.
        r_expert: the expert return: the dataset's mean episode return, or the protocol's
            override for this dataset (see ``expert_reference``).
        minari_normalized_score: with Minari's ``ref_min_score``/``ref_max_score``, computed
            from returns in the env those scores were made for (None if the dataset has none).
        weights_sha256: ``{file: sha256}`` of the policy's verified artifact files.
        env_id: env id evaluated on; env_spec: its Gymnasium spec JSON.
        recipe: the preprocessing recipe document.
        requirement_mismatches: recorded versions (dataset requirements, protocol
            ``library_versions``) the installed ones do not meet: ``{"package", "recorded",
            "installed", "source", "finding"}`` (not part of the audited claim: it describes
            the machine).
        wall_time_s: wall time of the episodes (s); env_steps: steps; steps_per_s: throughput.
        mcap_path: the audit log, if written.
        stochastic: None under a deterministic protocol; else ``"sampled: <what>"`` or
            ``"not available: <reason>"`` (the policy has no stochastic mode: the returns are
            its deterministic ones). Each episode samples from its own generator, seeded with
            its reset seed, so the returns do not depend on ``num_envs``.
        expert_reference: ``"override"`` (the protocol's ``expert_overrides``),
            ``"expert_sibling"`` (``manifests/expert_references.json``: the mean return of the
            dataset's expert sibling, named in the log's references) or ``"dataset_mean"``.
        minari_score_env: which env and returns ``minari_normalized_score`` comes from
            (:func:`~eval_harness.scoring.minari_score`), None without reference scores.
        episode_ids: the result's episodes' indices (start order), in ``returns`` order.
        discarded_episodes: ``first-to-finish``: episodes still running when the result was
            complete (not counted).
        base_seed: the base seed used (the protocol's, or the one drawn for ``seed: null``).
        spec_fills: spec fields the collection recipe filled (:attr:`EnvInfo.spec_fills`).
        videos: the MP4s recorded (``video_dir``), by episode; not part of the audited claim.
        normalized_score_missing: why there is no normalized score
            (:func:`~eval_harness.references.horizon_mismatch`), or None.
    """

    policy_id: str | None
    dataset: str
    protocol: Protocol
    returns: list[float]
    lengths: list[int]
    seeds: list[int]
    terminated: list[bool]
    return_mean: float
    return_std: float
    normalized_score: float | None
    r_random: float
    r_expert: float
    minari_normalized_score: float | None
    weights_sha256: dict[str, str]
    env_id: str
    env_spec: str
    recipe: dict[str, Any]
    requirement_mismatches: list[str] = field(default_factory=list)
    wall_time_s: float = 0.0
    env_steps: int = 0
    steps_per_s: float = 0.0
    mcap_path: str | None = None
    stochastic: str | None = None
    expert_reference: str = "dataset_mean"
    minari_score_env: dict[str, Any] | None = None
    episode_ids: list[int] = field(default_factory=list)
    discarded_episodes: list[int] = field(default_factory=list)
    base_seed: int = 0
    spec_fills: list[dict[str, Any]] = field(default_factory=list)
    videos: list[str] = field(default_factory=list)
    normalized_score_missing: str | None = None

    @property
    def protocol_id(self) -> str:
        """The protocol's stable id."""
        return self.protocol.id

    def to_dict(self) -> dict[str, Any]:
        """JSON-able dict (the protocol as its file document)."""
        d = asdict(self)
        d["protocol"] = self.protocol.to_dict()
        d["protocol_id"] = self.protocol_id
        return d

    def evaluation_doc(self) -> dict[str, Any]:
        """The ``evaluation`` block for provenance.json / the manifest (and the MCAP ``result``).

        ``episode_ids``, ``discarded_episodes`` and ``base_seed`` appear only under
        ``first-to-finish`` (under ``seeded-fixed`` they are ``0..n-1``, none and the protocol's
        seed).
        """
        selection = ({"episode_ids": self.episode_ids, "discarded_episodes": self.discarded_episodes,
                      "base_seed": self.base_seed}
                     if self.protocol.episode_selection == "first-to-finish" else {})
        return {"protocol_id": self.protocol_id, "protocol": self.protocol.to_dict(),
                "returns": self.returns, "lengths": self.lengths, "seeds": self.seeds,
                "return_mean": self.return_mean, "return_std": self.return_std,
                "normalized_score": self.normalized_score, "r_random": self.r_random,
                "r_expert": self.r_expert, "expert_reference": self.expert_reference,
                "minari_normalized_score": self.minari_normalized_score,
                "minari_score_env": self.minari_score_env, "env_id": self.env_id, **selection,
                **({"normalized_score_missing": self.normalized_score_missing}
                   if self.normalized_score_missing else {}),
                **({"stochastic": self.stochastic} if self.stochastic else {})}


def check_spaces(policy: Policy, info: EnvInfo, recipe: Any) -> None:
    """Refuse a policy whose observation/action spaces do not fit the env (before any run).

    Raises:
        SpaceMismatchError: names both shapes/spaces.
    """
    import gymnasium as gym

    env = make_env_fn(info)()
    try:
        raw, _ = env.reset(seed=0)
        shape = tuple(recipe.online(1).reset(0, raw).shape)
        if shape != tuple(policy.observation_shape):
            raise SpaceMismatchError(tuple(policy.observation_shape), shape,
                                     f"policy {policy.policy_id or policy.algorithm} does not fit "
                                     f"{info.env_id}'s observations after recipe '{recipe.id}'")
        space = env.action_space
        if policy.is_discrete != isinstance(space, gym.spaces.Discrete):
            raise SpaceMismatchError(policy.config["action_space"], space,
                                     f"action space of {info.env_id} does not match the policy")
        if policy.is_discrete and int(space.n) != int(policy.config["action_space"]["n"]):
            raise SpaceMismatchError(policy.config["action_space"]["n"], int(space.n),
                                     f"number of actions of {info.env_id} differs")
        if not policy.is_discrete and tuple(space.shape) != tuple(policy.config["action_space"]["shape"]):
            raise SpaceMismatchError(tuple(policy.config["action_space"]["shape"]), space.shape,
                                     f"action shape of {info.env_id} differs")
    finally:
        env.close()


def _resolve(policy_or_id: Policy | str, zoo: Any, dataset: str | None,
             device: str = "cpu:0") -> tuple[Policy, str, dict[str, str]]:
    """The policy, its dataset name and ``{file name: sha256}`` of the files loaded and verified.

    An id is resolved once to its manifest row; everything is then read from that concrete id
    in the same registry: config + weights (``load``), config + provenance (``info``) and the
    model card (``card``), each file checked against the row's sha256 as it is read.
    """
    from jumpstart_zoo.errors import IntegrityError
    from jumpstart_zoo.ids import parse_policy_id
    from jumpstart_zoo.registry.registry import registry_for

    if isinstance(policy_or_id, Policy):
        if dataset is None:
            raise SpaceMismatchError("a dataset name", None, "an in-memory policy needs dataset=")
        return policy_or_id, catalog.get(dataset).dataset, dict(policy_or_id.files)
    registry = registry_for(zoo, parse_policy_id(policy_or_id).revision)
    concrete = registry.resolve(policy_or_id)["policy_id"]
    policy = registry.load(concrete, device=device)
    card = registry.info(concrete)
    registry.card(concrete)  # verifies README.md
    files = {f["name"]: f["sha256"] for f in card.files}
    for name, sha in policy.files.items():  # the manifest must not have changed in between
        if files.get(name) != sha:
            raise IntegrityError(name, str(sha), str(files.get(name)),
                                 detail=f"the manifest changed while {concrete} was loading")
    return policy, card.provenance["dataset"]["name"], files


def evaluate(policy_or_id: Policy | str, protocol: Protocol | None = None, *, zoo: Any = None,
             mcap_path: str | Path | None = None, dataset: str | None = None,
             references_cache: str | Path | None = None, progress: bool = True,
             base_seed: int | None = None, device: str | None = "cpu",
             video_dir: str | Path | None = None, video_episodes: int | None = None,
             mcap_lite: bool = False) -> EvalResult:
    """Evaluate a policy under a protocol.

    Args:
        policy_or_id: a policy id (loaded and verified from ``zoo``) or a loaded Policy.
        protocol: default :class:`Protocol` () — 100 episodes, seed 0, the collection env.
        zoo: the zoo to load from (default zoo when None).
        mcap_path: write the audit log here.
        dataset: the training dataset (only for an in-memory Policy without provenance).
        references_cache: references file (default ``$JUMPSTART_ZOO_HOME/references.json``).
        progress: show a progress bar over episodes.
        base_seed: the base seed when the protocol's is null (default: drawn from OS entropy;
            replay passes the logged one). Ignored when the protocol has a seed.
        device: where a policy given by id runs (``cpu``, ``cuda``, ``cuda:N``, ``auto``; see
            :func:`jumpstart_zoo.devices.resolve_device`); an in-memory Policy stays where it is.
        video_dir: render episodes ``0..video_episodes-1`` of this very run to
            ``<video_dir>/episode-<k>.mp4`` (:mod:`eval_harness.video`; the returns are the
            same as without), and their frames to the log's ``/camera``.
        video_episodes: how many (default ``min(3, episodes)``).
        mcap_lite: the log holds only ``/steps`` and ``/episode`` (no Foxglove channels).

    Raises:
        VideoError: ``video_episodes`` outside ``[1, episodes]``, ``video_dir`` a file, or no
            offscreen OpenGL for MuJoCo; before anything is loaded.
        DeviceError: a device this machine does not have, before anything is loaded.
        InvalidPolicyId, PolicyNotFound, IntegrityError: bad id / artifact.
        EnvMismatchError: the recorded env cannot be rebuilt at its version.
        SpaceMismatchError: the policy does not fit the env.
    """
    import torch

    from jumpstart_zoo.datasets.minari_io import content_sha256, load_dataset
    from jumpstart_zoo.devices import resolve_device

    where = resolve_device(device)
    protocol = protocol or Protocol()
    if video_dir is not None:
        from .video import DEFAULT_VIDEO_EPISODES, check_video_request, configure_gl

        if video_episodes is None:
            video_episodes = min(DEFAULT_VIDEO_EPISODES, protocol.episodes)
        video_dir = check_video_request(video_dir, video_episodes, protocol.episodes)
        configure_gl()  # before the first MuJoCo renderer is made
    policy, dataset_name, files = _resolve(policy_or_id, zoo, dataset, where)
    minari_ds = load_dataset(dataset_name)
    info = env_info(dataset_name, protocol, minari_ds)
    recipe = recipe_from_config(policy.config["preprocessing"])
    check_spaces(policy, info, recipe)
    minari_id = catalog.get(dataset_name).minari_id
    refs = with_expert_reference(get_references(info, minari_ds, content_sha256(minari_ds),
                                                references_cache),
                                 protocol.expert_overrides, minari_id, dataset_name, info)
    seed = _base_seed(protocol, base_seed)

    meta = {"policy_id": str(policy.policy_id), "dataset": dataset_name,
            "dataset_sha256": refs.dataset_sha256,
            "references": json.dumps(refs.to_doc(), sort_keys=True),
            "protocol": json.dumps(protocol.to_dict(), sort_keys=True), "env_spec": info.spec_json,
            "recipe": json.dumps(recipe.to_config(), sort_keys=True),
            "libraries": json.dumps(library_versions(), sort_keys=True),
            "requirement_mismatches": json.dumps(info.requirement_mismatches, sort_keys=True),
            # the machine's kind, not its name: logs are published beside the policies
            "host": f"{platform.platform()}, {os.cpu_count()} CPUs",
            "created_at": dt.datetime.now(dt.UTC).isoformat()}
    step_s, fps = (_clock(info) if video_dir is not None or (mcap_path and not mcap_lite)
                   else (0.02, 30.0))
    logger = McapLogger(mcap_path, meta, files, lite=mcap_lite, dt_s=step_s,
                        time_limit=info.max_episode_steps,
                        camera=video_dir is not None) if mcap_path else None
    recorder = None
    if video_dir is not None:
        from .video import Recorder

        recorder = Recorder(video_dir, int(video_episodes or 0), seed, fps,
                            on_frame=logger.frame if logger else None)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    torch.manual_seed(seed)
    policy.seed(seed)  # episodes sample from their own generators (episode_seeds)
    try:
        def act(batch: np.ndarray, rewards: np.ndarray, seeds: np.ndarray) -> np.ndarray:
            return policy.act(batch, rewards=rewards, deterministic=protocol.deterministic,
                              episode_seeds=seeds)

        stats = _run_with_progress(act, policy, info, recipe, protocol, seed, logger, progress,
                                   recorder)
        returns = [e.episode_return for e in stats.episodes]
        mean = float(np.mean(returns))
        minari, minari_env = minari_score(info, protocol, minari_ds, mean,
                                          run=rerun(act, policy.reset, recipe, protocol, seed,
                                                    protocol.envs_for(policy.algorithm)))
        result = EvalResult(
            policy_id=policy.policy_id, dataset=dataset_name, protocol=protocol, returns=returns,
            lengths=[e.length for e in stats.episodes], seeds=[e.seed for e in stats.episodes],
            terminated=[e.terminated for e in stats.episodes], return_mean=mean,
            return_std=float(np.std(returns)),
            normalized_score=(None if refs.expert_not_comparable
                              else normalized_score(mean, refs.r_random, refs.r_expert)),
            normalized_score_missing=refs.expert_not_comparable,
            r_random=refs.r_random, r_expert=refs.r_expert, minari_normalized_score=minari,
            weights_sha256=files, env_id=info.env_id, env_spec=info.spec_json,
            recipe=recipe.to_config(), requirement_mismatches=info.requirement_mismatches,
            wall_time_s=stats.wall_time_s, env_steps=stats.env_steps, steps_per_s=stats.steps_per_s,
            mcap_path=str(mcap_path) if mcap_path else None, stochastic=_stochastic(policy, protocol),
            expert_reference=refs.expert_reference, minari_score_env=minari_env,
            episode_ids=[e.index for e in stats.episodes], discarded_episodes=stats.discarded,
            base_seed=seed, spec_fills=info.spec_fills)
        if logger:
            logger.finish({k: json.dumps(v) for k, v in result.evaluation_doc().items()})
        if recorder is not None:
            try:
                result.videos = [str(v) for v in recorder.commit(policy.policy_id, protocol.id)]
            except BaseException:
                if mcap_path:
                    Path(mcap_path).unlink(missing_ok=True)
                raise
    except BaseException:
        if logger:
            logger.abort()
        if recorder is not None:
            recorder.abort()
        raise
    finally:
        torch.set_num_threads(threads)
    return result


def _base_seed(protocol: Protocol, given: int | None) -> int:
    """The protocol's seed; for ``seed: null`` the given one or one drawn from OS entropy.

    Raises:
        ProtocolError: ``given`` is not an integer in ``[0, 2**31 - 1]``.
    """
    import secrets

    from .errors import ProtocolError

    if protocol.seed is not None:
        return protocol.seed
    if given is None:
        return secrets.randbelow(2**30)  # room for seed + i below 2**31
    if isinstance(given, bool) or not isinstance(given, int) or not 0 <= given < 2**31:
        raise ProtocolError("base_seed", given, "an integer in [0, 2**31 - 1]")
    return given


def _clock(info: EnvInfo) -> tuple[float, float]:
    """``(dt, fps)`` of the env (:func:`~eval_harness.video.env_clock`), from one env built here."""
    from .video import env_clock

    env = make_env_fn(info)()
    try:
        return env_clock(env)
    finally:
        env.close()


def _run_with_progress(act: Any, policy: Policy, info: EnvInfo, recipe: Any, protocol: Protocol,
                       seed: int, logger: McapLogger | None, progress: bool,
                       recorder: Any = None) -> Any:
    """The protocol's episodes (:func:`~eval_harness.runner.run_episodes`), with a bar.

    With a :class:`~eval_harness.video.Recorder`, its envs render the recorded episodes.
    """
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    make = (make_env_fn(info) if recorder is None
            else recorder.wrap(make_env_fn(info, render_mode="rgb_array")))
    common = {"episodes": protocol.episodes, "seed": seed, "num_envs": protocol.envs_for(policy.algorithm),
              "sink": logger, "row_seeds": True, "selection": protocol.episode_selection}
    if not progress:
        return run_episodes(act, policy.reset, make, recipe, **common)
    with Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(),
                  TimeElapsedColumn(), transient=True) as bar:
        task = bar.add_task(f"evaluating {policy.policy_id or policy.algorithm}", total=protocol.episodes)
        return run_episodes(act, policy.reset, make, recipe,
                            on_episode=lambda ep: bar.advance(task), **common)


def _stochastic(policy: Policy, protocol: Protocol) -> str | None:
    """:attr:`EvalResult.stochastic` for this policy under this protocol."""
    if protocol.deterministic:
        return None
    mode = policy.stochastic_mode
    return f"sampled: {mode}" if mode else f"not available: {policy.no_stochastic_reason}"
