"""Coverage against the catalogue: per-condition, per-split counts and what is still missing."""

from __future__ import annotations

from dataset_factory import Spec, make_dataset

from tasa_data.datasets.coverage import PAPER_SELF_TOUCH_EPISODES, coverage, coverage_for_root
from tasa_data.datasets.sidecar import EpisodeRecord
from tasa_data.datasets.tasks import get_task


def _rec(i, cond, outcome="unlabelled", split=None, task="coin"):
    cat = get_task(task)
    return EpisodeRecord(i, task, cond, split or cat.split(cond, i), outcome)


def test_coin_counts_usable_episodes_per_condition_and_split():
    left = {"coin": "1yen", "slot": "left"}
    records = [_rec(0, left, "success"), _rec(1, left, "failure"), _rec(2, left)]
    records.append(_rec(3, {"coin": "1yen", "slot": "middle"}))  # a test condition recorded anyway
    records.append(_rec(4, {"coin": "500yen", "slot": "right"}, split="test"))  # relabelled off the paper's split
    cov = coverage(records, "coin", train_target=2, test_target=1)
    row = next(r for r in cov.rows if r.condition == left and r.split == "train")
    assert (row.outcomes["success"], row.outcomes["failure"], row.usable, row.missing) == (1, 1, 2, 0)
    summary = cov.summary()
    # 6 train conditions (3 coins x left/right), 1 complete; 3 test conditions (middle), 1 complete
    assert summary["train"]["conditions"] == 6 and summary["train"]["complete"] == 1
    assert summary["train"]["missing"] == 5 * 2
    assert summary["test"]["missing"] == 2
    assert cov.split_differs == [4]
    lacking = {r.label for r in cov.lacking("train")}
    assert "coin=500yen slot=right" in lacking and "coin=1yen slot=left" not in lacking
    text = cov.format(only_lacking=True)
    assert "coin=1yen slot=left" not in text and "coin=1yen slot=right" in text
    assert "(paper split: train)" in cov.format()  # the relabelled episode is shown, flagged
    assert "train: 6 conditions, 1 complete, 5 lacking (10 episodes missing)" in text


def test_self_touch_target_is_the_papers_200_episodes_split_every_tenth():
    records = [_rec(i, {}, task="self_touch") for i in range(30)]
    cov = coverage(records, "self_touch")
    train, test = cov.rows
    assert train.target + test.target == PAPER_SELF_TOUCH_EPISODES and test.target == PAPER_SELF_TOUCH_EPISODES // 10
    assert (train.usable, test.usable) == (27, 3)


def test_coverage_of_a_dataset_and_the_cli(tmp_path, capsys):
    root = tmp_path / "clip"
    make_dataset(root, "clip", [Spec({"size": "big", "position": "front"}, length=4)])
    cov = coverage_for_root(root, train_target=1)
    assert cov.summary()["train"] == {"conditions": 4, "complete": 1, "lacking": 3, "episodes": 1, "missing": 3}
    from tasa_data.datasets.manage_cli import main

    assert main(["coverage", f"--root={root}", "--train_target=1", "--only_lacking=true"]) == 0
    out = capsys.readouterr().out
    assert "size=small position=back" in out and "size=big position=front" not in out
