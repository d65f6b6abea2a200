"""MCAP audit logs: every step of an evaluation, readable by standard MCAP tools.

This module is the public face of three smaller ones, one concept each:

- :mod:`eval_harness.mcap_format`: the record layouts (``/steps`` chunks, ``/episode``
  boundaries, the ``evaluation``/``artifacts``/``result`` metadata records), their JSON
  Schemas and the bounded array codec (:func:`encode_array`, :func:`decode_array`,
  :func:`array_sha256`);
- :mod:`eval_harness.mcap_writer`: :class:`McapLogger`, which writes them (and, unless the log
  is *lite*, the per-step Foxglove channels of :mod:`eval_harness.foxglove_channels`);
- :mod:`eval_harness.mcap_read`: :func:`read_log`, which reads a log back validated and
  bounded (:class:`LoggedRun`) and raises :class:`~eval_harness.errors.McapFormatError` with
  one line naming what is wrong.

Channels (JSON-encoded messages with a JSON Schema each):

- ``/steps``: consecutive steps in chunks of up to :data:`CHUNK` steps:
  ``{"steps": [{env, episode, t, reward, terminated, truncated}, ...], "observations": A,
  "actions": A, "obs_sha256": H}`` where ``A`` is ``{"dtype", "shape", "data"}`` (``data``:
  base64 of the C-order bytes of the stacked arrays, row ``i`` belonging to ``steps[i]``) and
  ``H`` is :func:`array_sha256` of the observations as logged (dtype, shape and bytes).
  ``observations`` are the policy inputs that chose the actions; ``reward`` is the float the
  env returned (JSON round-trips it exactly). Chunking keeps logging cheap (one JSON message per
  256 steps);
- ``/episode``: one message per episode boundary ``{env, episode, seed, return, length,
  terminated}``;
- unless the log is *lite*, per-step channels Foxglove plots (``/episode/reward``: reward,
  return, action, observation; ``/episode/log``; with video ``/camera`` frames) on a synthetic
  per-step timeline: :mod:`eval_harness.foxglove_channels`. They are a view of ``/steps`` and
  ``/episode``, and ``audit`` checks that view against them (:mod:`eval_harness.foxglove_audit`).

Metadata records (string → string maps; JSON documents as strings):

- ``evaluation``: ``policy_id``, ``dataset`` (catalog name), ``dataset_sha256`` (content hash of
  the local dataset), ``protocol``, ``env_spec`` (the rebuilt Gymnasium spec), ``recipe``,
  ``references`` (:meth:`~eval_harness.references.References.to_doc`: r_random, its 100
  returns and seeds, r_expert, how computed), ``libraries``, ``host``, ``created_at``;
- ``artifacts``: ``{file name: sha256}`` of the four artifact files as loaded and verified;
- ``result``, written last: the claimed per-episode returns, lengths, seeds and the score
  (:meth:`~eval_harness.evaluate.EvalResult.evaluation_doc`; under ``first-to-finish`` also
  ``episode_ids``, ``discarded_episodes`` and ``base_seed``: the steps of discarded episodes
  are logged too, and end without a terminal step).

The limits (:data:`MAX_LOG_BYTES`, ...) live in :mod:`eval_harness.mcap_read`, which reads them:
patch them there, not here.
"""

from __future__ import annotations

from .mcap_format import (
                          CHUNK,
                          MAX_ARRAY_BYTES,
                          OPTIONAL_RESULT,
                          REQUIRED_EVALUATION,
                          REQUIRED_RESULT,
                          array_sha256,
                          decode_array,
                          encode_array,
)
from .mcap_read import (
                          MAX_CHUNK_BYTES,
                          MAX_DECODED_BYTES,
                          MAX_LOG_BYTES,
                          MAX_MESSAGE_BYTES,
                          LoggedRun,
                          read_log,
                          scan_log,
)
from .mcap_writer import McapLogger

__all__ = ["McapLogger", "read_log", "scan_log", "LoggedRun", "encode_array", "decode_array",
           "array_sha256", "CHUNK", "MAX_LOG_BYTES", "MAX_ARRAY_BYTES", "MAX_CHUNK_BYTES",
           "MAX_MESSAGE_BYTES", "MAX_DECODED_BYTES", "REQUIRED_EVALUATION", "REQUIRED_RESULT",
           "OPTIONAL_RESULT"]
