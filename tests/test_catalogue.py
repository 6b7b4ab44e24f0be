"""Task catalogue splits and the episode sidecar."""

import json

import pytest

from tasa_data.datasets.sidecar import (
    EpisodeRecord,
    SidecarError,
    append_episode,
    episodes_path,
    read_episodes,
    write_episodes,
)
from tasa_data.datasets.tasks import TASKS, UnknownConditionError, get_task


def test_pencil_split_matches_paper():
    pencil = get_task("pencil")
    conds = list(pencil.conditions())
    assert len(conds) == 25
    train = [c for c in conds if pencil.split(c) == "train"]
    assert len(train) == 9
    assert {c["diameter"] for c in train} == {0.7, 1.3, 2.0}
    assert {c["angle"] for c in train} == {-20, 0, 20}
    assert pencil.split({"diameter": "0.9", "angle": "0"}) == "test"
    assert pencil.split({"diameter": 0.7, "angle": -10}) == "test"


def test_coin_and_clip_splits():
    coin, clip = get_task("coin"), get_task("clip")
    assert len(list(coin.conditions())) == 9 and len(list(clip.conditions())) == 6
    assert coin.split({"coin": "500yen", "slot": "middle"}) == "test"
    assert coin.split({"coin": "1yen", "slot": "left"}) == "train"
    assert clip.split({"size": "big", "position": "back"}) == "train"
    assert clip.split({"size": "small", "position": "middle"}) == "test"


def test_self_touch_splits_by_episode():
    st = get_task("self_touch")
    splits = [st.split(None, i) for i in range(20)]
    assert splits.count("test") == 2
    assert st.episode_steps == 400


def test_unknown_conditions_list_valid_values():
    pencil = get_task("pencil")
    with pytest.raises(UnknownConditionError, match="valid values: 0.7 mm, 0.9 mm"):
        pencil.validate({"diameter": 0.8, "angle": 0})
    with pytest.raises(UnknownConditionError, match="needs a value for angle"):
        pencil.validate({"diameter": 0.7})
    with pytest.raises(UnknownConditionError, match="no condition axis 'slot'"):
        pencil.validate({"diameter": 0.7, "angle": 0, "slot": "left"})
    with pytest.raises(UnknownConditionError, match="known tasks"):
        get_task("origami")


def test_task_strings_name_condition():
    assert "0.7 mm" in TASKS["pencil"].task_string({"diameter": 0.7, "angle": -20})
    assert "-20 deg" in TASKS["pencil"].task_string({"diameter": 0.7, "angle": -20})
    assert "100 yen" in TASKS["coin"].task_string({"coin": "100yen", "slot": "left"})


def test_sidecar_append_read_rewrite(tmp_path):
    rec = EpisodeRecord(episode_index=0, task="pencil", condition={"diameter": 0.7, "angle": -20}, split="train")
    append_episode(tmp_path, rec)
    append_episode(tmp_path, EpisodeRecord(episode_index=1, task="pencil", outcome="success", baseline=[1.0, 2.5]))
    got = read_episodes(tmp_path)
    assert [r.episode_index for r in got] == [0, 1]
    assert got[0].condition == {"diameter": 0.7, "angle": -20}
    assert got[1].outcome == "success" and got[1].baseline == [1.0, 2.5]
    with pytest.raises(SidecarError, match="already"):
        append_episode(tmp_path, rec)
    got[0].outcome = "failure"
    write_episodes(tmp_path, got)
    assert read_episodes(tmp_path)[0].outcome == "failure"


@pytest.mark.parametrize(
    "line, message",
    [
        ("{not json", "not valid JSON"),
        ("[1, 2]", "JSON object"),
        (json.dumps({"episode_index": 0}), "needs episode_index and task"),
        (json.dumps({"episode_index": -1, "task": "x"}), "non-negative"),
        (json.dumps({"episode_index": 0, "task": "x", "split": "val"}), "split"),
        (json.dumps({"episode_index": 0, "task": "x", "bogus": 1}), "unknown episode record keys"),
        (json.dumps({"episode_index": 0, "task": "x", "baseline": ["a"]}), "baseline"),
    ],
)
def test_sidecar_rejects_malformed_lines(tmp_path, line, message):
    path = episodes_path(tmp_path)
    path.parent.mkdir(parents=True)
    path.write_text(line + "\n")
    with pytest.raises(SidecarError, match=message):
        read_episodes(tmp_path)
