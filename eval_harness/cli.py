"""``jumpstart-eval``: run, audit and batch-re-evaluate (a thin typer layer).

Examples:
    jumpstart-eval run iql/antmaze-large-play/trial-42 --episodes 100 --mcap out.mcap
    jumpstart-eval audit out.mcap --replay
    jumpstart-eval batch --filter algorithm=iql --protocol jumpstart-study --zoo ./zoo
    jumpstart-eval batch --protocol jumpstart-study-legacy --zoo ./zoo

Library-version mismatches and spec fills are logged as one warning line each, once per
process, and recorded in the result (``--json``: ``requirement_mismatches``, ``spec_fills``).
"""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Annotated

import typer
from rich.console import Console
from rich.markup import escape

from jumpstart_zoo.cli import run_app
from jumpstart_zoo.devices import DEVICE_HELP

from .protocol import Protocol, list_protocols, load_protocol

__all__ = ["app", "main"]

app = typer.Typer(name="jumpstart-eval", no_args_is_help=True, add_completion=False,
                  help="Evaluate zoo policies under a stated protocol and audit the logs.")
console = Console()

ZooOpt = Annotated[str | None, typer.Option("--zoo", "-z", help="Zoo folder or hf://org/name.")]
JsonOpt = Annotated[bool, typer.Option("--json", help="Machine-readable JSON on stdout.")]
DeviceOpt = Annotated[str, typer.Option("--device", help="Where the policy runs: " + DEVICE_HELP + ".")]


def _protocol(protocol: str | None, episodes: int | None, seed: int | None, env: str | None,
              num_envs: int | None, max_steps: int | None, stochastic: bool,
              allow_env_mismatch: bool) -> Protocol:
    base = load_protocol(protocol) if protocol else Protocol()
    fields = base.fields()
    for key, value in (("episodes", episodes), ("seed", seed), ("env", env), ("num_envs", num_envs),
                       ("max_episode_steps", max_steps)):
        if value is not None:
            fields[key] = value
    if stochastic:
        fields["deterministic"] = False
    if allow_env_mismatch:
        fields["allow_env_mismatch"] = True
    return Protocol(**fields, name=base.name if fields == base.fields() else "")


def _record_root(zoo: str | None) -> Path:
    """The local zoo folder ``--record`` writes to.

    Raises:
        InvalidOption: the zoo is not a local folder (an ``hf://`` zoo is read-only here).
    """
    from jumpstart_zoo.errors import InvalidOption
    from jumpstart_zoo.registry.roots import LocalRoot, open_root

    root = open_root(zoo)
    if not isinstance(root, LocalRoot) or not root.writable:
        raise InvalidOption("--zoo", zoo, ["a local zoo folder"],
                            reason="--record stores the result in the zoo's "
                                   "manifests/evaluations.parquet; an hf:// zoo is read-only")
    return root.path


def _check_log_path(path: Path) -> None:
    """Refuse a ``--mcap`` path that cannot be written, before anything runs.

    Raises:
        McapFormatError: the path is a folder, or a file stands where a folder of it must be.
    """
    from .errors import McapFormatError

    if path.is_dir():
        raise McapFormatError(f"cannot write the log at {path}: it is a folder")
    for parent in path.absolute().parents:
        if parent.exists():
            if not parent.is_dir():
                raise McapFormatError(f"cannot write the log at {path}: {parent} is not a folder")
            return


@app.command("run")
def run_cmd(
    policy_id: Annotated[str, typer.Argument(help="e.g. iql/antmaze-large-play/trial-42")],
    zoo: ZooOpt = None,
    protocol: Annotated[str | None, typer.Option("--protocol", "-p", help="Protocol file, name "
                                                 "under manifests/protocols/, or id.")] = None,
    episodes: Annotated[int | None, typer.Option("--episodes", "-n")] = None,
    seed: Annotated[int | None, typer.Option("--seed")] = None,
    env: Annotated[str | None, typer.Option("--env", help="collection | eval")] = None,
    num_envs: Annotated[int | None, typer.Option("--num-envs")] = None,
    max_steps: Annotated[int | None, typer.Option("--max-steps")] = None,
    stochastic: Annotated[bool, typer.Option("--stochastic", help="Sample actions.")] = False,
    allow_env_mismatch: Annotated[bool, typer.Option("--allow-env-mismatch")] = False,
    mcap: Annotated[Path | None, typer.Option("--mcap", help="Write the audit log here.")] = None,
    record: Annotated[bool, typer.Option("--record", help="Store the result in the zoo.")] = False,
    device: DeviceOpt = "cpu",
    video: Annotated[Path | None, typer.Option("--video", help="Render the first episodes of "
                     "this run to OUT_DIR/episode-<k>.mp4 (and to the log's /camera).")] = None,
    video_episodes: Annotated[int | None, typer.Option("--video-episodes", help="How many "
                              "episodes --video records (default 3, at most --episodes).")] = None,
    mcap_lite: Annotated[bool, typer.Option("--mcap-lite", help="Only the audit channels in the "
                         "log (no per-step Foxglove channels, no frames).")] = False,
    as_json: JsonOpt = False,
) -> None:
    """Evaluate one policy (default protocol: 100 episodes, seed 0, the dataset's env).

    Example: jumpstart-eval run bc/demo-invertedpendulum-expert/seed-0 --episodes 100 --mcap bc.mcap

    Example: jumpstart-eval run ID --video videos/ --video-episodes 3 --mcap run.mcap
    """
    from jumpstart_zoo.devices import resolve_device

    from .batch import record_result
    from .evaluate import evaluate

    device = resolve_device(device)  # refused before anything loads
    proto = _protocol(protocol, episodes, seed, env, num_envs, max_steps, stochastic, allow_env_mismatch)
    record_root = _record_root(zoo) if record else None  # refused before anything runs
    if mcap is not None:
        _check_log_path(mcap)
    if video is not None:
        from .video import DEFAULT_VIDEO_EPISODES, check_video_request, configure_gl

        video_episodes = (min(DEFAULT_VIDEO_EPISODES, proto.episodes) if video_episodes is None
                          else video_episodes)
        check_video_request(video, video_episodes, proto.episodes)  # refused before anything runs
        configure_gl()  # MUJOCO_GL before MuJoCo's renderer is first made
    elif video_episodes is not None:
        from .errors import VideoError

        raise VideoError("--video-episodes", video_episodes, "to be given with --video OUT_DIR")
    result = evaluate(policy_id, proto, zoo=zoo, mcap_path=mcap, device=device, video_dir=video,
                      video_episodes=video_episodes, mcap_lite=mcap_lite)
    if record_root is not None:
        record_result(result, record_root)
    if as_json:
        sys.stdout.write(json.dumps(result.to_dict(), indent=1) + "\n")
        return
    score = "—" if result.normalized_score is None else f"{result.normalized_score:.4f}"
    console.print(f"[bold]{escape(str(result.policy_id))}[/bold] on {escape(result.env_id)} under "
                  f"{result.protocol_id}")
    console.print(f"  episodes {len(result.returns)} ({result.protocol.episode_selection}"
                  + (f", {len(result.discarded_episodes)} discarded" if result.discarded_episodes
                     else "") + f", base seed {result.base_seed})  return "
                  f"{result.return_mean:.2f} ± {result.return_std:.2f}  normalized {score}  "
                  f"(R_random {result.r_random:.2f}, R_expert {result.r_expert:.2f}: "
                  f"{result.expert_reference})")
    if result.normalized_score_missing:
        console.print(f"  no normalized score: {escape(result.normalized_score_missing)}")
    if result.minari_normalized_score is not None and result.minari_score_env:
        where = result.minari_score_env
        console.print(f"  Minari ref-score normalization: {result.minari_normalized_score:.4f} "
                      f"(in {escape(str(where['env_id']))}, the dataset's {where['spec']}, limit "
                      f"{where['max_episode_steps']}: {where['returns']} returns)")
    console.print(f"  {result.env_steps} steps in {result.wall_time_s:.1f} s "
                  f"({result.steps_per_s:.0f} steps/s)")
    if mcap:
        console.print(f"  audit log: {escape(str(mcap))}")
    for path in result.videos:
        console.print(f"  video: {escape(path)}")


@app.command("audit")
def audit_cmd(
    path: Annotated[Path, typer.Argument(help="An MCAP evaluation log.")],
    replay: Annotated[bool, typer.Option("--replay", help="Prove the claim: reload the policy "
                                         "(all four files verified), rebuild env and references "
                                         "from scratch, re-run every episode and compare every "
                                         "step and the score.")] = False,
    zoo: ZooOpt = None,
    allow_long: Annotated[bool, typer.Option("--allow-long", help="Replay a protocol of more "
                                             "than the study's 100 episodes or with a time limit "
                                             "above the env's own.")] = False,
    as_json: JsonOpt = False,
) -> None:
    """Check an evaluation log. Without --replay this is a consistency check only.

    Plain audit recomputes the returns and checks the log agrees with itself (an edited log can).

    --replay proves the result: artifact hashes, dataset, env spec, recipe, references, steps.

    Example: jumpstart-eval audit bc.mcap --replay
    """
    from .audit import audit

    report = audit(path, replay=replay, zoo=zoo, allow_long=allow_long)
    if as_json:
        sys.stdout.write(json.dumps(report.__dict__) + "\n")
        return
    console.print(f"[green]audit passed[/green]: {escape(report.policy_id)}, {report.episodes} episodes, "
                  f"{report.steps} steps" + (", replayed step by step" if report.replayed else
                                             " (consistency check only; --replay proves it)"))


@app.command("batch")
def batch_cmd(
    zoo: Annotated[str, typer.Option("--zoo", "-z", help="Local zoo folder.")],
    filter_: Annotated[list[str] | None, typer.Option("--filter", help="key=value "
                       "(algorithm, dataset, collection, expert_source); repeatable.")] = None,
    protocol: Annotated[str | None, typer.Option("--protocol", "-p")] = None,
    mcap_dir: Annotated[Path | None, typer.Option("--mcap-dir")] = None,
    workers: Annotated[int, typer.Option("--workers", help="Local executor: processes.")] = 1,
    device: DeviceOpt = "cpu",
    executor: Annotated[str, typer.Option("--executor", help="local | ray (one Ray task per "
                                          "policy; results recorded here)")] = "local",
    ray_address: Annotated[str | None, typer.Option("--ray-address", help="auto | host:port | "
                           "ray://host:port (default: start a local Ray)")] = None,
    ray_cpus: Annotated[int | None, typer.Option("--ray-cpus", help="CPUs of the local Ray")] = None,
    cpus_per_task: Annotated[float, typer.Option("--cpus-per-task")] = 1.0,
    gpus_per_task: Annotated[float, typer.Option("--gpus-per-task", help="> 0: each task "
                             "evaluates on the GPU Ray assigns it")] = 0.0,
    max_retries: Annotated[int, typer.Option("--max-retries", help="Reruns of a Ray task whose "
                           "worker or node died")] = 3,
    as_json: JsonOpt = False,
) -> None:
    """Re-evaluate many policies under one protocol; resumable.

    Example: jumpstart-eval batch --zoo ./zoo --filter algorithm=iql --protocol jumpstart-study

    On a Ray cluster: jumpstart-eval batch --zoo ./zoo --executor ray --ray-address auto
    """
    from jumpstart_zoo.errors import InvalidPolicyId

    from .batch import batch_evaluate

    filters: dict[str, str] = {}
    for item in filter_ or []:
        key, sep, value = item.partition("=")
        if not sep or key not in ("algorithm", "dataset", "collection", "expert_source"):
            raise InvalidPolicyId(item, "filter", "filters are key=value with key one of "
                                                  "algorithm, dataset, collection, expert_source")
        filters[key] = value
    proto = load_protocol(protocol) if protocol else Protocol()
    report = batch_evaluate(zoo, proto, filters=filters, mcap_dir=mcap_dir, workers=workers,
                            device=device, executor=executor, ray_address=ray_address,
                            ray_num_cpus=ray_cpus, cpus_per_task=cpus_per_task,
                            gpus_per_task=gpus_per_task, max_retries=max_retries)
    if as_json:
        sys.stdout.write(json.dumps(report.__dict__) + "\n")
        return
    console.print(f"protocol {proto.id}: evaluated {len(report.evaluated)}, already recorded "
                  f"{len(report.skipped)}, failed {len(report.failed)}")
    for pid, why in report.failed:
        console.print(f"  [red]failed[/red] {escape(pid)}: {escape(why)}")


@app.command("protocols")
def protocols_cmd() -> None:
    """List the protocol files shipped under manifests/protocols/."""
    for name, proto in list_protocols().items():
        console.print(f"{name}: {proto.id} {json.dumps(proto.fields())}")


def main() -> None:
    """Console-script entry point (typed errors → one line, exit code 2)."""
    run_app(app)
