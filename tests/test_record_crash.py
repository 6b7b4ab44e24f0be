"""tasa-record killed with SIGKILL mid-session: every saved episode survives, the partial one does not exist,
and the next session records into the same dataset."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import pytest
from conftest import OPEN_GATE_ARGS

from tasa_data.datasets import sidecar

pytestmark = pytest.mark.e2e

FRAMES = 8  # 0.8 s episodes at 10 Hz


def _cmd(root, episodes: int) -> list[str]:
    return [
        sys.executable,
        "-m",
        "tasa_data.recorders.record_cli",
        "--rig=fake",
        "--task=self_touch",
        f"--episodes={episodes}",
        "--episode_s=0.8",
        "--headless=true",
        "--baseline_s=0.2",
        f"--root={root}",
        "--log_level=WARNING",
        *OPEN_GATE_ARGS,
    ]


def _saved(root) -> int:
    try:
        return len(sidecar.read_episodes(root))
    except sidecar.SidecarError:  # a line being appended right now
        return -1


def test_sigkill_loses_only_the_episode_in_progress(tmp_path, host_floor):
    root = tmp_path / "self_touch"
    scratch = tmp_path / "t"  # the recorder's temp folder (short: the fake hand's socket path lives in it)
    scratch.mkdir()
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "PYTHONUNBUFFERED": "1", "TMPDIR": str(scratch)}
    proc = subprocess.Popen(_cmd(root, 100), env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        deadline = time.monotonic() + 120
        while _saved(root) < 2:
            if proc.poll() is not None:
                err = proc.stderr.read().decode()
                host_floor.excuse("tasa-record stopped before it saved two episodes", err)
                raise AssertionError(err[-2000:])
            if time.monotonic() >= deadline:
                host_floor.excuse("no two episodes saved within 120 s", "timed out: no two episodes in 120 s")
            assert time.monotonic() < deadline, "no two episodes saved within 120 s"
            time.sleep(0.05)
        time.sleep(0.4)  # into the next episode (or its save)
        proc.send_signal(signal.SIGKILL)
        proc.wait(30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(30)
        proc.stderr.close()
    saved_before = max(_saved(root), 0)  # may hold a torn last line: repair trims it
    # The killed recorder's children see themselves orphaned and exit; the folders they served from go with them
    # (torch's own compile cache may stay: it is a cache, not the recorder's).
    deadline = time.monotonic() + 20
    while (left := sorted(p.name for p in scratch.glob("tasa-*"))) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert not left, f"the killed recorder left {left} in its temp folder"

    done = subprocess.run(_cmd(root, 1), env=env, capture_output=True, text=True, timeout=180)
    if done.returncode != 0:
        host_floor.excuse(f"the next session exited {done.returncode}", done.stderr)
    assert done.returncode == 0, done.stderr[-2000:]

    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    ds = LeRobotDataset(f"local/{root.name}", root=root)
    records = sidecar.read_episodes(root)
    # Every saved episode is there; one more may have been journaled (saved) just before the kill;
    # the episode being recorded at the kill is gone, and the new session added one.
    assert saved_before + 1 <= ds.num_episodes <= saved_before + 2
    assert [r.episode_index for r in records] == list(range(ds.num_episodes))
    assert all(r.length == FRAMES for r in records)  # no partial episode
    assert ds.num_frames == FRAMES * ds.num_episodes
    assert not list((root / "meta" / "tasa" / "journal").glob("*.npz"))
