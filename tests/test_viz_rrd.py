"""tasa-viz and the live display write .rrd files that Rerun's own reader opens, with the expected entities."""

import threading
import time

import numpy as np
import pytest
from test_eval_fixtures import pinch_episode, write_dataset

from tasa_data.hand import DEFAULT_PROFILE as P
from tasa_data.viz.cli import main as viz_main
from tasa_data.viz.logger import arrows_entity, force_entity, heatmap_entity, joint_entity


def _read(path):
    """(entity paths, {entity: rows of non-static data}, blueprints) through rerun's RrdReader."""
    import rerun.experimental as rx

    reader = rx.RrdReader(path)
    store = reader.store()
    paths = set(store.schema().entity_paths())
    rows: dict[str, int] = {}
    for chunk in store.stream().to_chunks():
        if not chunk.is_static:
            rows[chunk.entity_path] = rows.get(chunk.entity_path, 0) + chunk.num_rows
    return paths, rows, reader.blueprints()


def _values(path, entity):
    import rerun.experimental as rx

    out = []
    for chunk in rx.RrdReader(path).store().stream().to_chunks():
        if chunk.entity_path == entity and not chunk.is_static:
            rb = chunk.to_record_batch()
            name = next(n for n in rb.schema.names if n.endswith("Scalars:scalars"))
            frames = rb.column(rb.schema.names.index("frame")).to_pylist()
            vals = [v[0] for v in rb.column(rb.schema.names.index(name)).to_pylist()]
            out.extend(zip(frames, vals))
    return [v for _, v in sorted(out)]


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    return write_dataset(tmp_path_factory.mktemp("viz") / "self_touch", n=2, T=30)


def test_tasa_viz_save_writes_tactile_and_joint_entities(dataset, tmp_path):
    out = tmp_path / "ep1.rrd"
    rc = viz_main([f"--root={dataset}", "--episode=1", f"--save={out}"])
    assert rc == 0
    paths, rows, blueprints = _read(out)
    for tip in P.tip_names:
        assert f"/{heatmap_entity(tip)}" in paths and rows[f"/{heatmap_entity(tip)}"] == 30
        assert f"/{arrows_entity(tip)}" in paths and rows[f"/{arrows_entity(tip)}"] == 30
        assert rows[f"/{force_entity(tip)}"] == 30
    for j in P.joint_names:
        assert rows[f"/{joint_entity('state', j)}"] == 30
        assert rows[f"/{joint_entity('action', j)}"] == 30
    assert "/timing/tactile_age_ms" in paths
    assert "/hand/links/thumb" in paths  # forward kinematics drew the fingers
    assert blueprints, "the .rrd carries the default blueprint"
    # joint values round-trip: what the viewer shows is the episode's measured joints
    frames, _ = pinch_episode(1, 30)
    got = _values(out, f"/{joint_entity('state', P.joint_names[0])}")
    assert np.allclose(got, frames["observation.state"][:, 0], atol=1e-6)
    assert np.allclose(_values(out, "/timing/tactile_age_ms"), 2.0)


def test_tasa_viz_rejects_missing_episode(dataset, tmp_path, capsys):
    rc = viz_main([f"--root={dataset}", "--episode=7", f"--save={tmp_path / 'x.rrd'}"])
    assert rc == 2
    assert "episodes [7] are not in" in capsys.readouterr().err


def test_live_display_never_blocks_and_counts_drops(tmp_path):
    from tasa_data.viz.live import LiveDisplay

    frames, _ = pinch_episode(0, 20)
    path = tmp_path / "live.rrd"
    display = LiveDisplay(P, save_path=path, queue_size=2)
    # Stall the logging thread so the queue fills: log_frame must still return at once.
    gate = threading.Event()
    real = display.logger.log_frame

    def slow(*a, **k):
        gate.wait(10)
        return real(*a, **k)

    display.logger.log_frame = slow
    t0 = time.monotonic()
    accepted = [
        display.log_frame({k: v[t] for k, v in frames.items()}, {"xela": {"rate_hz": 100.0}}) for t in range(20)
    ]
    assert time.monotonic() - t0 < 5.0  # generous: it only copies and enqueues
    gate.set()
    display.close()
    s = display.stats()
    assert s["dropped"] == accepted.count(False) and s["dropped"] >= 17
    assert s["logged"] == accepted.count(True) and s["errors"] == 0
    assert not any(t.name == "viz-live" and t.is_alive() for t in threading.enumerate())
    paths, rows, _ = _read(path)
    assert rows[f"/{heatmap_entity(P.tip_names[0])}"] == s["logged"]
    assert "/health/xela/rate_hz" in paths
