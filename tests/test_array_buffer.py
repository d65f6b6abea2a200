"""The vectorized mini-batch sampler gives d3rlpy's own batches, field for field, batch after batch."""

import numpy as np
import pytest
from conftest import ATARI, CONTINUOUS, DISCRETE
from d3rlpy.dataset import MDPDataset

from jumpstart_zoo.datasets.array_buffer import ArrayReplayBuffer

FIELDS = ("observations", "actions", "rewards", "next_observations", "next_actions", "terminals",
          "intervals")


def _same_batches(buffer: ArrayReplayBuffer, batch: int, rounds: int = 5) -> None:
    for r in range(rounds):
        np.random.seed(100 + r)
        ours = buffer.sample_transition_batch(batch)
        np.random.seed(100 + r)
        theirs = MDPDataset.sample_transition_batch(buffer, batch)
        for name in FIELDS:
            a, b = getattr(ours, name), getattr(theirs, name)
            assert a.dtype == b.dtype == np.float32 and a.shape == b.shape, name
            assert np.array_equal(a, b), (name, r)
        assert len(ours.transitions) == batch
        for mine, other in zip(ours.transitions[:3], theirs.transitions[:3], strict=True):
            assert np.array_equal(mine.rewards_to_go, other.rewards_to_go)


def test_terminals_timeouts_and_episode_ends_are_picked_as_d3rlpy_picks_them():
    """Short episodes ending in terminals and in timeouts, so that many draws hit an end."""
    rng = np.random.default_rng(0)
    n = 40
    terminals = np.zeros(n, dtype=np.float32)
    timeouts = np.zeros(n, dtype=np.float32)
    terminals[[4, 11, 25]] = 1
    timeouts[[7, 18, 39]] = 1
    buffer = ArrayReplayBuffer(observations=rng.normal(size=(n, 3)).astype(np.float32),
                               actions=rng.normal(size=(n, 2)).astype(np.float32),
                               rewards=rng.normal(size=(n, 1)).astype(np.float32),
                               terminals=terminals, timeouts=timeouts)
    _same_batches(buffer, 64, rounds=20)
    assert buffer._layout["obs"] is buffer.episodes[0].observations.base  # gathered in place


@pytest.mark.parametrize("dataset", [CONTINUOUS, DISCRETE, ATARI])
def test_the_demo_datasets_sample_the_same_batches(minari_dir, dataset):
    from jumpstart_zoo import catalog
    from jumpstart_zoo.datasets.convert import to_mdp_dataset
    from jumpstart_zoo.datasets.minari_io import load_dataset
    from jumpstart_zoo.preprocessing import default_recipe

    ds = load_dataset(dataset)
    recipe = default_recipe(catalog.get(dataset).domain, ds.observation_space)
    converted = to_mdp_dataset(ds, recipe=recipe)
    assert isinstance(converted.mdp, ArrayReplayBuffer)
    _same_batches(converted.mdp, 32)


def test_a_buffer_that_grows_is_laid_out_again():
    rng = np.random.default_rng(1)
    terminals = np.zeros(10, dtype=np.float32)
    terminals[-1] = 1
    buffer = ArrayReplayBuffer(observations=rng.normal(size=(10, 2)).astype(np.float32),
                               actions=rng.normal(size=(10, 1)).astype(np.float32),
                               rewards=np.ones((10, 1), dtype=np.float32), terminals=terminals,
                               timeouts=np.zeros(10, dtype=np.float32))
    _same_batches(buffer, 8, rounds=2)
    extra = MDPDataset(observations=rng.normal(size=(6, 2)).astype(np.float32),
                       actions=rng.normal(size=(6, 1)).astype(np.float32),
                       rewards=np.full((6, 1), 2.0, dtype=np.float32),
                       terminals=np.array([0, 0, 0, 0, 0, 1], dtype=np.float32),
                       timeouts=np.zeros(6, dtype=np.float32))
    buffer.append_episode(extra.episodes[0])
    _same_batches(buffer, 16, rounds=5)
    assert buffer._layout["n"] == 16 and buffer._layout["obs"].shape[0] == 16  # a copy now
