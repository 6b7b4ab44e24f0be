"""Success tables from the paper's own numbers: totals, test marks, Wilson intervals, Fisher, PNG."""

import numpy as np
import pytest

from tasa_data.datasets.sidecar import EpisodeRecord
from tasa_data.datasets.tasks import get_task
from tasa_data.evaluation.stats import fisher_exact
from tasa_data.evaluation.tables import SuccessTable, TableInputError, table_from_records

# Paper Table (pencil lead), rows angle -20..+20, columns diameter 0.7, 0.9, 1.3, 1.4, 2.0.
RT = [[0, 1, 3, 3, 3], [1, 2, 3, 3, 4], [2, 2, 4, 4, 5], [1, 3, 3, 3, 5], [1, 2, 2, 2, 4]]
SELF = [[3, 4, 6, 6, 7], [5, 6, 7, 7, 8], [5, 5, 8, 8, 9], [4, 4, 6, 7, 8], [4, 3, 5, 5, 6]]


def _counts(grid):
    task = get_task("pencil")
    d, a = task.axes
    return {(dv, av): (grid[i][j], 10) for i, av in enumerate(a.values) for j, dv in enumerate(d.values)}


def test_pencil_table_reproduces_paper_totals(tmp_path):
    task = get_task("pencil")
    table = SuccessTable(task, {"RT only": _counts(RT), "RT+Self": _counts(SELF)})
    md = table.to_markdown()
    assert "66/250 = 26%" in md and "146/250 = 58%" in md
    assert "0.9 (t)" in md and "1.4 (t)" in md and "0.7 (t)" not in md
    assert "| -10 (t) |" in md and "| -20 |" in md
    s = table.summary()
    f = s["fisher"][0]
    assert f["p_value"] == pytest.approx(fisher_exact(66, 250, 146, 250).p_value)
    assert s["policies"]["RT only"]["train"]["n"] == 90  # 3 diameters x 3 angles x 10
    png = table.to_png(tmp_path / "pencil.png")
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    from matplotlib.image import imread

    assert imread(png).shape[0] > 100


def test_clip_table_from_sidecar_records_marks_middle_test():
    task = get_task("clip")
    recs = []
    i = 0
    for cond in task.conditions():
        for trial in range(3):
            for policy, wins in (("RT only", 1), ("RT+Self", 3)):
                recs.append(
                    EpisodeRecord(
                        episode_index=i,
                        task="clip",
                        condition=cond,
                        outcome="success" if trial < wins else "failure",
                        extra={"policy": policy},
                    )
                )
                i += 1
    recs.append(EpisodeRecord(episode_index=i, task="clip", condition={"size": "big", "position": "back"}))
    table = table_from_records(task, recs, order=["RT only", "RT+Self"])
    md = table.to_markdown()
    assert "| middle (t) |" in md and "6/18 = 33%" in md and "18/18 = 100%" in md
    with pytest.raises(TableInputError, match="no labelled trials for policy ghost"):
        table_from_records(task, recs, order=["ghost"])


def test_condition_less_task_has_no_table():
    with pytest.raises(TableInputError, match="no conditions"):
        SuccessTable(get_task("self_touch"), {"x": {}})


def test_missing_cells_are_dashes():
    task = get_task("coin")
    t = SuccessTable(task, {"p": {("1yen", "left"): (7, 10)}})
    rates, text, test = t.grid("p")
    assert text[0][0] == "7/10" and np.isnan(rates[1, 1]) and test[1].all()
