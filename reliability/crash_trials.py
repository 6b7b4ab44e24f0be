"""`make crash-trials`: kill tasa-record at random points, restart it, and prove no saved episode is ever lost.

    .venv/bin/python reliability/crash_trials.py                  # 50 kills on the simulated rig
    .venv/bin/python reliability/crash_trials.py --trials 5 --rig fake

Each trial starts `tasa-record --headless` on the same dataset, waits for it to save at least one new
episode (recording resumes after the previous kill), then kills it (SIGKILL, or SIGTERM one time in
four) after a random delay that lands in the baseline capture, the middle of an episode or its save.
Right after the recorder reports an episode saved, the harness reads that episode back from the
dataset and keeps a hash of its frames. After each kill it checks that every episode reported saved is
still there and hashes the same after the repair that the next start runs (`tasa_data.datasets.repair
.repair`), that stock `LeRobotDataset` loads the dataset with one episode per sidecar record, and that
`tasa-dataset check` passes (in-process every trial, through the CLI every `--cli_check_every`). It counts
the entries in /dev/shm before and after the trials and names any shared-memory file a killed recorder left.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import random
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

RESULTS = ROOT / "reliability" / "results"
SAVED_RE = re.compile(r"saved episode (\d+) \((\d+) frames")
FRAME_COLUMNS_SKIP = ("index", "task_index")  # renumbered by lerobot on load; not part of what was recorded


def episode_hash(root: Path, episode_index: int) -> tuple[str, int] | None:
    """(sha256 of the episode's recorded columns in frame order, frames), or None when it is not on disk."""
    import numpy as np
    import pyarrow.compute as pc
    import pyarrow.parquet as pq

    digest = hashlib.sha256()
    rows = 0
    tables = []
    for f in sorted((root / "data").glob("*/*.parquet")):
        if f.name.startswith("."):
            continue
        t = pq.read_table(f)
        t = t.filter(pc.equal(t.column("episode_index"), episode_index))
        if t.num_rows:
            tables.append(t)
    if not tables:
        return None
    import pyarrow as pa

    t = pa.concat_tables(tables).sort_by("frame_index")
    rows = t.num_rows
    for name in sorted(t.column_names):
        if name in FRAME_COLUMNS_SKIP:
            continue
        col = t.column(name).to_pylist() if t.schema.field(name).type == pa.string() else None
        if col is not None:
            digest.update(json.dumps(col).encode())
        else:
            values = t.column(name).to_numpy(zero_copy_only=False)
            if values.dtype == object:
                values = np.stack([np.asarray(v) for v in values])
            digest.update(name.encode() + np.ascontiguousarray(values).tobytes())
    return digest.hexdigest(), rows


SHM_DIR = Path("/dev/shm")
SHM_NAME_RE = re.compile(r"^tasa-[a-z]+-(\d+)-\d+$")  # tasa-allegro-PID-NS, tasa-board-PID-NS


def shm_entries() -> set[str]:
    """The names in /dev/shm (empty where the system has none)."""
    try:
        return set(os.listdir(SHM_DIR))
    except OSError:
        return set()


def shm_left_by(pids: set[int], names: set[str]) -> list[str]:
    """The toolkit's shared-memory files in `names` made by one of the processes `pids`."""
    out = []
    for name in sorted(names):
        m = SHM_NAME_RE.match(name)
        if m and int(m.group(1)) in pids:
            out.append(name)
    return out


def record_cmd(root: Path, rig: str, episode_s: float, seed: int) -> list[str]:
    return [
        sys.executable,
        "-m",
        "tasa_data.recorders.record_cli",
        f"--rig={rig}",
        "--task=self_touch",
        "--episodes=100000",
        f"--episode_s={episode_s}",
        "--headless=true",
        "--baseline_s=0.2",
        "--keep_degraded=true",  # durability is tried here, not freshness: the quality gate keeps, marked
        f"--seed={seed}",
        f"--root={root}",
        "--log_level=WARNING",
    ]


class _Watcher:
    """Reads the recorder's stderr; hashes each episode as soon as it is reported saved."""

    def __init__(self, proc: subprocess.Popen, root: Path, kept: dict[int, tuple[str, int]]) -> None:
        self.proc, self.root, self.kept = proc, root, kept
        self.saved_now: list[int] = []
        self.problems: list[str] = []
        self.tail: list[str] = []
        self.event = threading.Event()
        self.thread = threading.Thread(target=self._run, name="crash-trial-watch", daemon=True)
        self.thread.start()

    def _run(self) -> None:
        assert self.proc.stderr is not None
        for raw in self.proc.stderr:
            line = raw.decode("utf-8", "replace").rstrip()
            self.tail = [*self.tail[-30:], line]
            m = SAVED_RE.search(line)
            if m:
                idx = int(m.group(1))
                h = episode_hash(self.root, idx)
                if h is None:
                    self.problems.append(f"episode {idx} reported saved but not found in the dataset")
                else:
                    self.kept[idx] = h
                self.saved_now.append(idx)
                self.event.set()


def verify(root: Path, kept: dict[int, tuple[str, int]], cli_check: bool) -> list[str]:
    """Problems with the dataset after a kill (repair first, as the next start does); [] when all is well."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from tasa_data.datasets import sidecar
    from tasa_data.datasets.check import check_dataset
    from tasa_data.datasets.repair import repair

    problems = []
    repair(root)
    for idx, (h, frames) in sorted(kept.items()):
        now = episode_hash(root, idx)
        if now is None:
            problems.append(f"saved episode {idx} LOST")
        elif now != (h, frames):
            problems.append(f"saved episode {idx} CHANGED ({frames} -> {now[1]} frames)")
    ds = LeRobotDataset(f"local/{root.name}", root=root)
    records = sidecar.read_episodes(root)
    if ds.num_episodes != len(records) or [r.episode_index for r in records] != list(range(ds.num_episodes)):
        problems.append(f"LeRobotDataset has {ds.num_episodes} episodes, sidecar {len(records)}")
    if ds.num_episodes < len(kept):
        problems.append(f"LeRobotDataset has {ds.num_episodes} episodes, {len(kept)} were saved")
    report = check_dataset(root)
    problems += [f"check: {p}" for p in report.problems]
    if cli_check:
        done = subprocess.run(
            [sys.executable, "-m", "tasa_data.datasets.cli", "check", f"--root={root}"],
            capture_output=True,
            text=True,
            timeout=300,
        )
        if done.returncode != 0:
            problems.append(f"tasa-dataset check failed: {(done.stdout + done.stderr).strip()[-300:]}")
    return problems


def run_trials(
    root: Path,
    trials: int = 50,
    seed: int = 0,
    rig: str = "sim",
    episode_s: float = 0.5,
    cli_check_every: int = 10,
    start_timeout_s: float = 180.0,
    log=print,
) -> dict:
    """Run the kill/restart trials on `root`; the summary as a dict (also what --json writes)."""
    rng = random.Random(seed)
    kept: dict[int, tuple[str, int]] = {}
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "PYTHONUNBUFFERED": "1"}
    kills = {"SIGKILL": 0, "SIGTERM": 0}
    phases = {"before_first_save": 0, "after_save": 0}
    resumed = 0
    problems: list[str] = []
    trial_seconds = []
    t_start = time.monotonic()
    shm_before = shm_entries()
    recorder_pids: set[int] = set()
    for trial in range(trials):
        t0 = time.monotonic()
        proc = subprocess.Popen(
            record_cmd(root, rig, episode_s, seed * 1000 + trial), env=env, stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
        )  # fmt: skip
        recorder_pids.add(proc.pid)
        watcher = _Watcher(proc, root, kept)
        early = rng.random() < 0.1  # some kills land during start-up, before this session saved anything
        sig = signal.SIGTERM if rng.random() < 0.25 else signal.SIGKILL
        try:
            if early:
                time.sleep(rng.uniform(0.5, 6.0))
                phases["before_first_save"] += 1
            else:
                if not watcher.event.wait(start_timeout_s):
                    raise RuntimeError(
                        f"trial {trial}: no episode saved within {start_timeout_s:.0f} s; recorder said: "
                        + " | ".join(watcher.tail[-5:])
                    )
                resumed += 1
                # Anywhere in the next episode: baseline capture, recording, or the save itself.
                time.sleep(rng.uniform(0.0, episode_s + 1.5))
                phases["after_save"] += 1
            if proc.poll() is not None:
                problems.append(f"trial {trial}: recorder exited by itself (rc {proc.returncode}) before the kill")
            else:
                proc.send_signal(sig)
                kills[sig.name] += 1
            proc.wait(60)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait(60)
        watcher.thread.join(30)
        problems += [f"trial {trial}: {p}" for p in watcher.problems]
        found = verify(root, kept, cli_check=bool(cli_check_every) and (trial + 1) % cli_check_every == 0)
        problems += [f"trial {trial}: {p}" for p in found]
        trial_seconds.append(time.monotonic() - t0)
        log(
            f"trial {trial + 1}/{trials}: {sig.name} {'at start-up' if early else 'after a save'}, "
            f"{len(watcher.saved_now)} saved this run, {len(kept)} kept; "
            + ("OK" if not found and not watcher.problems else f"PROBLEMS: {found + watcher.problems}")
        )
    lost = sum("LOST" in p or "CHANGED" in p for p in problems)
    final = verify(root, kept, cli_check=True)
    problems += [f"final: {p}" for p in final]
    # Shared memory: the PD process's block and the sample board are unlinked as soon as they are made, so no
    # kill leaves one. Growth counts every entry (other programs on the machine too); left counts the recorders'.
    shm_after = shm_entries()
    shm_left = shm_left_by(recorder_pids, shm_after)
    if shm_left:
        problems.append(f"/dev/shm: {len(shm_left)} shared-memory files of killed recorders left: {shm_left[:5]}")
    return {
        "kind": "crash_trials",
        "rig": rig,
        "trials": trials,
        "kills": kills,
        "kill_points": phases,
        "sessions_resumed": resumed,
        "episodes_saved": len(kept),
        "saved_episodes_lost": lost,
        "shm_entries_before": len(shm_before),
        "shm_entries_after": len(shm_after),
        "shm_growth": len(shm_after) - len(shm_before),
        "shm_left_by_recorders": shm_left,
        "problems": problems,
        "seconds": round(time.monotonic() - t_start, 1),
        "seconds_per_trial": round(sum(trial_seconds) / max(1, len(trial_seconds)), 1),
    }


def print_summary(s: dict) -> None:
    print("\n" + "=" * 72 + "\nCRASH TRIALS\n" + "=" * 72)
    print(f"  kills                    {s['kills']['SIGKILL'] + s['kills']['SIGTERM']} ({s['kills']})")
    print(f"  kill points              {s['kill_points']}")
    print(f"  sessions that resumed    {s['sessions_resumed']}")
    print(f"  episodes saved (kept)    {s['episodes_saved']}")
    print(f"  saved episodes lost      {s['saved_episodes_lost']}   (goal: 0)")
    print(
        f"  /dev/shm entries         {s['shm_entries_before']} before, {s['shm_entries_after']} after (growth "
        f"{s['shm_growth']}); left by the killed recorders: {len(s['shm_left_by_recorders'])}   (goal: 0)"
    )
    print(f"  problems                 {len(s['problems'])}")
    for p in s["problems"][:20]:
        print(f"    - {p}")
    print(f"  time                     {s['seconds']:.0f} s ({s['seconds_per_trial']:.1f} s per trial)")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description="Kill tasa-record at random points and check no saved episode is lost.")
    ap.add_argument("--trials", type=int, default=50, help="kill/restart trials (default 50)")
    ap.add_argument("--rig", default="sim", choices=("sim", "fake"), help="rig backend of tasa-record")
    ap.add_argument("--episode_s", type=float, default=0.5, help="episode length (s)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--root", default="", help="dataset folder (default: a fresh temporary one)")
    ap.add_argument("--cli_check_every", type=int, default=10, help="run `tasa-dataset check` every N trials")
    ap.add_argument("--json", default=str(RESULTS / "crash_trials.json"), help="report file ('' for none)")
    args = ap.parse_args(argv)
    import tempfile

    with tempfile.TemporaryDirectory(prefix="tasa-crash-") as tmp:
        root = Path(args.root) if args.root else Path(tmp) / "self_touch"
        summary = run_trials(root, args.trials, args.seed, args.rig, args.episode_s, args.cli_check_every)
    print_summary(summary)
    if args.json:
        out = Path(args.json)
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps(summary, indent=1) + "\n", encoding="utf-8")
        print(f"crash trials: report in {out}")
    return 0 if not summary["problems"] else 1


if __name__ == "__main__":
    raise SystemExit(main())
