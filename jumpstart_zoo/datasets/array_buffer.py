"""A d3rlpy ``MDPDataset`` whose transition mini-batches are gathered with numpy in one step.

d3rlpy's ``ReplayBuffer.sample_transition_batch`` draws ``B`` indices one ``np.random.randint``
at a time and builds ``B`` ``Transition`` objects in Python before stacking them: 42% of a BC
gradient step at batch 256 on the demo pendulum data (22.5 of 53 s over 3000 steps, profiled).
:class:`ArrayReplayBuffer` lays every transition of the buffer out once, in the buffer's own
order (``buffer[i]`` is the ``(episode, index)`` d3rlpy would pick for index ``i``), and then
gathers a mini-batch by fancy indexing:

- the indices are ``np.random.randint(N, size=B)``, which the legacy global ``RandomState``
  draws as the same ``B`` values as ``B`` calls of ``np.random.randint(N)`` (d3rlpy seeds it), so
  the batches are the ones d3rlpy's loop would sample, value for value;
- each field is what ``BasicTransitionPicker`` gives: the observation and action at the index,
  its reward, the next observation and action (zeros at a terminal step), ``terminal`` 1.0 only
  at the last step of a terminated episode, ``interval`` 1; everything cast to float32 as
  ``TransitionMiniBatch.from_transitions`` does;
- ``transitions`` is a lazy sequence that builds d3rlpy's own ``Transition`` objects with the
  buffer's picker only when something reads it (d3rlpy's Cal-QL, for returns-to-go).

The layout is made on first use and kept; a buffer that gains transitions afterwards (an
online buffer: not how this project trains) is laid out again. Another transition picker than
the basic one (frame stacking, sparse rewards, n-step) falls back to d3rlpy's own sampling.
``tests/test_array_buffer.py`` checks every field against d3rlpy's sampler, batch after batch.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
from d3rlpy.dataset import MDPDataset
from d3rlpy.dataset.mini_batch import TransitionMiniBatch
from d3rlpy.dataset.transition_pickers import BasicTransitionPicker

__all__ = ["ArrayReplayBuffer"]


class _LazyTransitions(Sequence):
    """``Transition`` objects of sampled indices, built by the buffer's picker when read."""

    def __init__(self, buffer: Any, picker: Any, indices: np.ndarray):
        self._buffer, self._picker, self._indices = buffer, picker, indices

    def __len__(self) -> int:
        return len(self._indices)

    def __getitem__(self, i: Any) -> Any:
        if isinstance(i, slice):
            return [self[j] for j in range(*i.indices(len(self)))]
        episode, index = self._buffer[int(self._indices[i])]
        return self._picker(episode, index)


class ArrayReplayBuffer(MDPDataset):
    """``d3rlpy.dataset.MDPDataset`` with vectorized ``sample_transition_batch`` (same batches).

    Constructed exactly as ``MDPDataset`` (observations, actions, rewards, terminals, timeouts,
    action space and size).
    """

    _layout: dict[str, Any] | None = None

    def _lay_out(self) -> dict[str, Any]:
        n = self._buffer.transition_count
        pairs = [self._buffer[i] for i in range(n)]
        episodes: list[Any] = []
        first: dict[int, int] = {}
        for episode, _ in pairs:
            if id(episode) not in first:
                first[id(episode)] = len(episodes)
                episodes.append(episode)
        ep = np.array([first[id(e)] for e, _ in pairs], dtype=np.int64)
        t = np.array([i for _, i in pairs], dtype=np.int64)
        last = np.array([e.size() - 1 for e in episodes], dtype=np.int64)[ep]
        terminal = np.array([e.terminated for e in episodes], dtype=bool)[ep] & (t == last)
        fields = [[np.asarray(e.observations) for e in episodes], [np.asarray(e.actions) for e in episodes],
                  [np.asarray(e.rewards) for e in episodes]]
        # d3rlpy's episodes are slices of the arrays the dataset was made from: gathered from
        # those in place (an Atari dataset is not copied); else laid out anew
        bases = tuple(_root(f[0]) for f in fields)
        starts = _offsets(fields, bases)
        if starts is None:
            obs, actions, rewards = (np.concatenate(f) for f in fields)
            starts = np.cumsum([0] + [len(a) for a in fields[1]])[:-1]
        else:
            obs, actions, rewards = bases
        here = starts[ep] + t
        # the next step of a terminal transition is masked below; point it at itself (in range)
        nxt = np.where(terminal, here, here + 1)
        return {"n": n, "obs": obs, "actions": actions, "rewards": rewards, "here": here,
                "next": nxt, "terminal": terminal}

    def sample_transition_batch(self, batch_size: int) -> TransitionMiniBatch:
        """A mini-batch of ``batch_size`` transitions drawn uniformly, as d3rlpy draws them."""
        picker = self._transition_picker
        if type(picker) is not BasicTransitionPicker or not isinstance(self.episodes[0].observations,
                                                                         np.ndarray):
            return super().sample_transition_batch(batch_size)
        layout = self._layout
        if layout is None or layout["n"] != self._buffer.transition_count:
            layout = self._layout = self._lay_out()
        idx = np.random.randint(layout["n"], size=batch_size)
        here, nxt, terminal = layout["here"][idx], layout["next"][idx], layout["terminal"][idx]
        keep = (~terminal).reshape((-1,) + (1,) * (layout["obs"].ndim - 1))
        next_obs = np.where(keep, layout["obs"][nxt], 0).astype(np.float32)
        keep_a = (~terminal).reshape((-1,) + (1,) * (layout["actions"].ndim - 1))
        next_actions = np.where(keep_a, layout["actions"][nxt], 0).astype(np.float32)
        return TransitionMiniBatch(
            observations=layout["obs"][here].astype(np.float32),
            actions=layout["actions"][here].astype(np.float32),
            rewards=layout["rewards"][here].astype(np.float32),
            next_observations=next_obs, next_actions=next_actions,
            terminals=terminal.astype(np.float32).reshape(-1, 1),
            intervals=np.ones((batch_size, 1), dtype=np.float32),
            transitions=_LazyTransitions(self._buffer, picker, idx))


def _root(a: np.ndarray) -> Any:
    """The array ``a`` is a view of (``a`` itself when it owns its data)."""
    while isinstance(a.base, np.ndarray):
        a = a.base
    return a


def _offsets(fields: list[list[np.ndarray]], bases: tuple[Any, ...]) -> np.ndarray | None:
    """Each episode's first row in the base arrays, or None.

    None unless every field of every episode is a slice of its base: same dtype and row
    stride, in bounds, and the same first row in all three fields.
    """
    starts = None
    for arrays, base in zip(fields, bases, strict=True):
        if not isinstance(base, np.ndarray) or base.ndim == 0 or base.strides[0] <= 0:
            return None
        origin, row = base.__array_interface__["data"][0], base.strides[0]
        found = []
        for a in arrays:
            delta = a.__array_interface__["data"][0] - origin
            if (a.dtype != base.dtype or a.strides != base.strides or delta % row
                    or not 0 <= delta // row <= len(base) - len(a)):
                return None
            found.append(delta // row)
        found_arr = np.asarray(found, dtype=np.int64)
        if starts is not None and not np.array_equal(starts, found_arr):
            return None
        starts = found_arr
    return starts
