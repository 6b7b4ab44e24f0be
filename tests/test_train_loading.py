"""The dataset read into arrays once: episodes whole and in order, split from the sidecar, clear errors."""

from __future__ import annotations

import numpy as np
import pytest
from policy_data import write_dataset

from tasa_data.datasets.loading import DatasetLoadError, load_episodes
from tasa_data.hand import DEFAULT_PROFILE


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    return write_dataset(tmp_path_factory.mktemp("load") / "ds", n_episodes=5, length=12, test_every=3, seed=4)


def test_all_episodes_whole_and_in_order(dataset):
    a = load_episodes(dataset, split=None)
    assert a.num_episodes == 5 and a.num_frames == 60
    assert a.state.shape == (60, DEFAULT_PROFILE.n_joints) and a.state.dtype == np.float32
    assert a.tactile.shape == (60, DEFAULT_PROFILE.n_tactile)
    assert a.action.shape == (60, DEFAULT_PROFILE.n_joints)
    assert a.episode_index.tolist() == [0, 1, 2, 3, 4]
    assert a.starts.tolist() == [0, 12, 24, 36, 48] and a.lengths.tolist() == [12] * 5
    assert set(a.timing) == {
        "timing.tick_ns",
        "timing.follower_ns",
        "timing.tactile_ns",
        "timing.action_ns",
        "timing.leader_ns",
    }
    assert a.profile() == DEFAULT_PROFILE
    # The same values as lerobot's own item access.
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    ds = LeRobotDataset("local/ds", root=dataset)
    item = ds[a.starts[3] + 5]
    np.testing.assert_array_equal(item["observation.tactile"].numpy(), a.tactile[a.starts[3] + 5])
    np.testing.assert_array_equal(item["action"].numpy(), a.action[a.starts[3] + 5])


def test_split_and_episode_selection(dataset):
    train = load_episodes(dataset, split="train")
    test = load_episodes(dataset, split="test")
    assert train.episode_index.tolist() == [0, 1, 3, 4] and test.episode_index.tolist() == [2]
    assert all(r.split == "test" for r in test.records)
    only = load_episodes(dataset, split="train", episodes=[1, 2, 4])
    assert only.episode_index.tolist() == [1, 4]
    full = load_episodes(dataset, split=None)
    np.testing.assert_array_equal(only.state[only.episode_slice(1)], full.state[full.episode_slice(4)])
    sub = full.select([4, 0])
    assert sub.episode_index.tolist() == [4, 0] and sub.starts.tolist() == [0, 12]


def test_errors_name_what_to_check(dataset, tmp_path):
    with pytest.raises(DatasetLoadError, match="split"):
        load_episodes(dataset, split="validation")
    with pytest.raises(DatasetLoadError, match="not in"):
        load_episodes(dataset, split=None, episodes=[99])
    with pytest.raises(DatasetLoadError, match="info.json"):
        load_episodes(tmp_path)
