"""The harness as ``jumpstart_zoo``'s plugins, found by entry point.

- ``jumpstart_zoo.evaluators`` → :func:`evaluate_for_training`: ``jumpstart-zoo train``/``sweep``
  evaluate runs through it, so training is evaluated by the harness without ``jumpstart_zoo``
  importing it.
- ``jumpstart_zoo.references`` → :func:`references_for_import`: ``import-jumpstart`` normalizes
  the study's reported raw returns with this harness's references.
- ``jumpstart_zoo.previews`` → :func:`render_preview`: ``publish --with-video`` and
  ``retrain-p95 --with-video`` attach a few seconds of a rollout to the artifact.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from jumpstart_zoo.policy import Policy

from .evaluate import evaluate
from .protocol import STUDY_PROTOCOL, load_protocol

__all__ = ["evaluate_for_training", "references_for_import", "render_preview",
           "PREVIEW_SECONDS"]

#: Length of a published preview (seconds of the env's clock).
PREVIEW_SECONDS = 4.0


def evaluate_for_training(policy: Policy, *, dataset: str, protocol: str | None = None) -> dict[str, Any]:
    """Evaluate a freshly trained (unpublished) policy; the provenance ``evaluation`` document.

    Args:
        policy: the in-memory policy.
        dataset: its training dataset (catalog short name).
        protocol: a protocol file, name or id (default: the study's protocol).
    """
    proto = load_protocol(protocol) if protocol else STUDY_PROTOCOL
    return evaluate(policy, proto, dataset=dataset, progress=False).evaluation_doc()


def render_preview(policy: Policy, out_path: str | Path, *, dataset: str,
                   protocol: str | None = None, seconds: float = PREVIEW_SECONDS) -> Path:
    """Render the first ``seconds`` of episode 0 of the protocol's run to an MP4 preview.

    The episode is the protocol's own (its seed, its env), run as a one-episode evaluation with
    :mod:`eval_harness.video`; the preview keeps its first ``seconds × fps`` frames (H.264,
    ``yuv420p``, ``+faststart``). Written to a temporary name and renamed.

    Args:
        policy: the policy (loaded or freshly trained).
        out_path: where the MP4 goes.
        dataset: its training dataset (catalog short name).
        protocol: a protocol file, name or id (default: the study's protocol).
        seconds: preview length, > 0.

    Returns:
        ``out_path``.
    """
    import tempfile
    from pathlib import Path as _Path

    from .errors import VideoError
    from .protocol import Protocol
    from .video import video_path

    if not (0 < seconds <= 60):
        raise VideoError("seconds", seconds, "a preview of more than 0 and at most 60 s")
    proto = load_protocol(protocol) if protocol else STUDY_PROTOCOL
    fields = proto.fields()
    fields["episodes"] = 1
    one = Protocol(**fields, name="")
    out = _Path(out_path)
    with tempfile.TemporaryDirectory(prefix="jumpstart-preview-") as tmp:
        evaluate(policy, one, dataset=dataset, progress=False, video_dir=_Path(tmp) / "v",
                 video_episodes=1, mcap_lite=True)
        _trim(video_path(_Path(tmp) / "v", 0), out, seconds)
    return out


def _trim(source: Path, out: Path, seconds: float) -> None:
    """Re-encode the first ``seconds`` of an MP4 (same size and rate) to ``out`` atomically."""
    import av

    tmp = out.with_name(f".{out.name}.incomplete")
    try:
        with av.open(str(source)) as src, av.open(str(tmp), mode="w", format="mp4",
                                                    options={"movflags": "+faststart"}) as dst:
            inp = src.streams.video[0]
            rate = inp.average_rate or 30
            stream = dst.add_stream("libx264", rate=rate)
            stream.width, stream.height = inp.codec_context.width, inp.codec_context.height
            stream.pix_fmt = "yuv420p"
            stream.options = {"crf": "28", "preset": "veryfast"}
            limit = max(1, int(float(rate) * seconds))
            for n, frame in enumerate(src.decode(inp)):
                if n >= limit:
                    break
                for packet in stream.encode(frame.reformat(format="yuv420p")):
                    dst.mux(packet)
            for packet in stream.encode(None):
                dst.mux(packet)
        tmp.replace(out)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def references_for_import(dataset: str) -> dict[str, Any]:
    """The references of a locally available dataset under the study's protocol.

    The same (cached) references :func:`~eval_harness.evaluate.evaluate` scores with: 100 seeded
    random-policy episodes in the collection env (seconds for the demo envs; computed once and
    kept in ``$JUMPSTART_ZOO_HOME/references.json``) and the dataset's mean episode return, or
    the protocol's expert override (the 8 PointMaze datasets).

    Args:
        dataset: catalog short name or Minari id.

    Returns:
        ``{"r_random", "r_expert"}`` (undiscounted returns), the ``protocol_id`` they were
        computed under, ``dataset_sha256``, ``env_id``, ``max_episode_steps``, ``method`` and
        ``expert_reference`` (``"override"``, ``"expert_sibling"`` or ``"dataset_mean"``).

    Raises:
        DatasetNotFound: not in the catalog. FileNotFoundError: not available locally.
        EnvMismatchError, UnsafeEnvSpecError: its env cannot be rebuilt here.
        ReferencesError: the dataset's mean return belongs to another time limit than the
            study's evaluation (:func:`~eval_harness.references.horizon_mismatch`) and the
            protocol has no override for it: there is no comparable ``R_expert``.
    """
    import logging

    from jumpstart_zoo import catalog
    from jumpstart_zoo.datasets.minari_io import content_sha256, load_dataset

    from .envs import env_info
    from .errors import ReferencesError
    from .references import get_references, horizon_mismatch, with_expert_reference

    ds = load_dataset(dataset)
    # No version-mismatch warning here: it belongs to evaluation results, which record it, and
    # the importer's CLI keeps its one-line errors.
    logger = logging.getLogger("eval_harness")
    level = logger.level
    logger.setLevel(logging.ERROR)
    try:
        info = env_info(dataset, STUDY_PROTOCOL, ds)
    finally:
        logger.setLevel(level)
    minari_id = catalog.get(dataset).minari_id
    overrides = STUDY_PROTOCOL.expert_overrides
    # known before the random episodes run: an override is never a mismatch, a data mean may be
    why = horizon_mismatch(info, "override" if minari_id in overrides else "dataset_mean")
    if why:
        raise ReferencesError(why)
    refs = with_expert_reference(get_references(info, ds, content_sha256(ds)), overrides,
                                 minari_id, dataset)
    return {"r_random": refs.r_random, "r_expert": refs.r_expert,
            "protocol_id": STUDY_PROTOCOL.id, "dataset_sha256": refs.dataset_sha256,
            "env_id": info.env_id, "max_episode_steps": info.max_episode_steps,
            "method": refs.method, "expert_reference": refs.expert_reference}
