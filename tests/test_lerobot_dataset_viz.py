"""Stock lerobot-dataset-viz opens a toolkit dataset and saves an .rrd with its joints and actions."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from test_lerobot_stock_e2e import lerobot_env

from tasa_data.hand import DEFAULT_PROFILE as P

BIN = Path(sys.executable).parent
STEPS = 30


@pytest.fixture(scope="module")
def toolkit_dataset(tmp_path_factory) -> Path:
    from tasa_data.sim.generate import write_dataset

    root = tmp_path_factory.mktemp("viz") / "self_touch"
    write_dataset(root, "self_touch", n_episodes=2, steps=STEPS, seed=3, ground_truth=False)
    return root


def _scalar_rows(path: Path) -> dict[str, list[tuple[int, list[float]]]]:
    """{entity: [(frame_index, values)]} of the non-static Scalars in an .rrd, read with rerun's own reader."""
    import rerun.experimental as rx

    out: dict[str, list[tuple[int, list[float]]]] = {}
    for chunk in rx.RrdReader(str(path)).store().stream().to_chunks():
        if chunk.is_static:
            continue
        rb = chunk.to_record_batch()
        names = rb.schema.names
        col = next(n for n in names if n.endswith("Scalars:scalars"))
        frames = rb.column(names.index("frame_index")).to_pylist()
        values = rb.column(names.index(col)).to_pylist()
        out.setdefault(chunk.entity_path, []).extend(zip(frames, values))
    return {k: sorted(v) for k, v in out.items()}


def _episode_column(root: Path, key: str, episode: int) -> np.ndarray:
    import pyarrow.compute as pc
    import pyarrow.parquet as pq

    table = pq.read_table(sorted((root / "data").rglob("*.parquet")))
    table = table.filter(pc.equal(table["episode_index"], episode)).sort_by("frame_index")
    return np.asarray(table[key].to_pylist(), dtype=np.float32)


@pytest.mark.e2e
def test_stock_dataset_viz_saves_rrd_of_toolkit_episode(toolkit_dataset, tmp_path):
    out_dir = tmp_path / "rrd"
    cmd = [
        str(BIN / "lerobot-dataset-viz"),
        "--repo-id=local/self_touch",
        f"--root={toolkit_dataset}",
        "--episode-index=1",
        "--save=1",
        f"--output-dir={out_dir}",
        "--num-workers=0",
    ]
    r = subprocess.run(cmd, env=lerobot_env(tmp_path), cwd=tmp_path, capture_output=True, text=True, timeout=240)
    assert r.returncode == 0, r.stderr[-3000:]
    rrd = out_dir / "local_self_touch_episode_1.rrd"
    assert rrd.is_file()

    import rerun.experimental as rx

    paths = set(rx.RrdReader(str(rrd)).store().schema().entity_paths())
    assert {"/state", "/action"} <= paths
    # What stock viz does not show (tasa-viz does): no tactile entity at all.
    assert not any("tactile" in p for p in paths)

    rows = _scalar_rows(rrd)
    for entity, key in (("/state", "observation.state"), ("/action", "action")):
        frames = [f for f, _ in rows[entity]]
        assert frames == list(range(STEPS)), entity
        logged = np.asarray([v for _, v in rows[entity]], dtype=np.float32)
        assert logged.shape == (STEPS, P.n_joints)
        # The logged values are episode 1's, not episode 0's.
        np.testing.assert_allclose(logged, _episode_column(toolkit_dataset, key, 1), rtol=1e-6, atol=1e-6)
        assert not np.allclose(logged, _episode_column(toolkit_dataset, key, 0))
