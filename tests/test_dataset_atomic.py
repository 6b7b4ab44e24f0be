"""Interrupted edits: a delete or relabel killed mid-way leaves a loadable dataset with the old or the new content."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest
from dataset_factory import Spec, load_stock, make_dataset, markers

from tasa_data.datasets import atomic, curate, sidecar
from tasa_data.datasets.atomic import DatasetEditError, recover

SPECS = [Spec({"coin": "1yen", "slot": s}, source_id=i + 1) for i, s in enumerate(("left", "middle", "right"))]
OLD = [1, 2, 3]
NEW_AFTER_DELETE = [1, 3]


@pytest.fixture(scope="module")
def base(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("atomic") / "coin"
    make_dataset(root, "coin", SPECS)
    return root


@pytest.fixture
def root(base, tmp_path) -> Path:
    dst = tmp_path / "coin"
    shutil.copytree(base, dst)
    return dst


def _quiet(_: str) -> None:
    pass


def _killed_at(step: str, fn) -> None:
    """Run `fn` in a forked child that SIGKILLs itself when the edit reaches `step`."""
    pid = os.fork()
    if pid == 0:  # child: never return into pytest
        try:

            def hook(name: str) -> None:
                if name == step:
                    os.kill(os.getpid(), signal.SIGKILL)

            atomic.fault_hook = hook
            fn()
        finally:
            os._exit(3)
    deadline = time.monotonic() + 180  # a child stuck after fork fails the test instead of hanging it
    while True:
        done, status = os.waitpid(pid, os.WNOHANG)
        if done:
            break
        if time.monotonic() > deadline:
            os.kill(pid, signal.SIGKILL)
            os.waitpid(pid, 0)
            pytest.fail(f"forked edit did not reach {step!r} in time")
        time.sleep(0.02)
    assert os.WIFSIGNALED(status) and os.WTERMSIG(status) == signal.SIGKILL, f"child did not die at {step}"


def _content(root: Path) -> tuple[list[int], list[int], list[str]]:
    """(frame markers, sidecar source ids, sidecar outcomes): enough to tell old from new, and to see a mix."""
    recs = sidecar.read_episodes(root)
    return markers(root), [r.extra["source_id"] for r in recs], [r.outcome for r in recs]


pytestmark = pytest.mark.filterwarnings("ignore:This process .* is multi-threaded:DeprecationWarning")


@pytest.mark.parametrize(("step", "applied"), [("verified", False), ("swapped", True)])
def test_killed_delete_leaves_old_or_new_never_a_mix(root, step, applied):
    _killed_at(step, lambda: curate.delete_episodes(root, curate.EpisodeQuery(episodes=[1]), report=_quiet))
    # Before any recovery the path already holds a complete dataset.
    expect = NEW_AFTER_DELETE if applied else OLD
    assert _content(root)[:2] == (expect, expect)
    done = recover(root)
    assert any(("was applied" if applied else "not applied") in line for line in done)
    assert sorted(p.name for p in root.parent.iterdir()) == ["coin"]  # staging and journal gone
    assert _content(root)[:2] == (expect, expect)
    if applied:  # the next edit works on the recovered dataset
        curate.delete_episodes(root, curate.EpisodeQuery(episodes=[0]), report=_quiet)
        assert markers(root) == expect[1:]


@pytest.mark.parametrize(("step", "applied"), [("verified", False), ("swapped", True)])
def test_killed_relabel_of_condition_leaves_old_or_new(root, step, applied):
    def edit():
        curate.relabel(root, curate.EpisodeQuery(episodes=[0]), condition={"coin": "500yen"}, report=_quiet)

    _killed_at(step, edit)
    recover(root)
    rec = sidecar.read_episodes(root)[0]
    ds = load_stock(root)
    want = "500yen" if applied else "1yen"
    assert rec.condition["coin"] == want
    assert want.replace("yen", " yen") in ds[0]["task"]  # frames and sidecar agree
    assert ds.meta.total_episodes == 3


def test_fallback_without_exchange_rolls_the_verified_copy_forward(root, monkeypatch):
    monkeypatch.setattr(atomic, "_renameat2_exchange", lambda a, b: False)
    _killed_at(
        "moved-old-aside", lambda: curate.delete_episodes(root, curate.EpisodeQuery(episodes=[1]), report=_quiet)
    )
    assert not root.exists()  # the only moment the two-rename fallback leaves no dataset at the path
    done = recover(root)
    assert "completed" in done[0]
    assert _content(root)[:2] == (NEW_AFTER_DELETE, NEW_AFTER_DELETE)
    assert sorted(p.name for p in root.parent.iterdir()) == ["coin"]


def test_failure_between_steps_leaves_the_dataset_unchanged(root):
    def boom(step: str) -> None:
        if step == "verified":
            raise OSError("disk full")

    atomic.fault_hook = boom
    try:
        with pytest.raises(OSError, match="disk full"):
            curate.delete_episodes(root, curate.EpisodeQuery(episodes=[1]), report=_quiet)
    finally:
        atomic.fault_hook = None
    assert _content(root)[:2] == (OLD, OLD)
    assert sorted(p.name for p in root.parent.iterdir()) == ["coin"]


def test_killed_sidecar_rewrite_keeps_old_records_and_temp_file_is_cleaned(root):
    _killed_at(
        "never",
        lambda: (
            setattr(atomic.sidecar, "atomic_write_text", _torn_write),
            curate.relabel(root, curate.EpisodeQuery(episodes=[0]), outcome="failure", report=_quiet),
        ),
    )
    assert [r.outcome for r in sidecar.read_episodes(root)] == ["unlabelled"] * 3
    assert list((root / sidecar.SIDECAR_DIR).glob(".*.tmp-*"))
    done = recover(root)
    assert any("torn temporary file" in line for line in done)
    assert not list((root / sidecar.SIDECAR_DIR).glob(".*.tmp-*"))


def _torn_write(path: Path, text: str) -> None:
    """sidecar.atomic_write_text killed half-way through writing its temporary file."""
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    tmp.write_text(text[: len(text) // 2], encoding="utf-8")
    os.kill(os.getpid(), signal.SIGKILL)


def test_a_live_edit_is_refused_and_a_dead_one_recovered(root):
    journal = atomic.journal_path(root)
    sleeper = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        journal.write_text(json.dumps({"id": "x", "command": "delete-episodes", "pid": sleeper.pid}))
        with pytest.raises(DatasetEditError, match=f"process {sleeper.pid}"):
            curate.delete_episodes(root, curate.EpisodeQuery(episodes=[0]), report=_quiet)
    finally:
        sleeper.kill()
        sleeper.wait()
    atomic.staging_path(root).mkdir()
    (atomic.staging_path(root) / "half").write_text("x")
    done = recover(root)
    assert any("removed" in line for line in done) and not journal.exists()
    assert markers(root) == OLD


@pytest.mark.e2e
def test_sigkill_at_a_random_moment_from_another_process(root):
    """A real `tasa-dataset delete-episodes` process killed while it works: old or new, never a mix."""
    script = textwrap.dedent(
        f"""
        import sys
        sys.argv = ["tasa-dataset", "delete-episodes", "--root={root}", "--episodes=[1]"]
        from tasa_data.datasets.manage_cli import main
        sys.exit(main(sys.argv[1:]))
        """
    )
    env = {**os.environ, "HF_HUB_OFFLINE": "1"}
    proc = subprocess.Popen(
        [sys.executable, "-c", script], env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL
    )
    staging = atomic.staging_path(root)
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and proc.poll() is None and not staging.exists():
        time.sleep(0.01)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    recover(root)
    state = _content(root)[:2]
    assert state in ((OLD, OLD), (NEW_AFTER_DELETE, NEW_AFTER_DELETE))
    assert sorted(p.name for p in root.parent.iterdir()) == ["coin"]
