"""Dataset read benchmark: a compacted toolkit dataset against the stock lerobot writer's dataset, same frames.

Datasets of the same synthetic frames (1,000 episodes x 80 frames = 80k frames, the default hand profile):
- "stock": written with stock lerobot's `LeRobotDataset.create` + `add_frame` + `save_episode` + `finalize`
  (100 episodes; the 1,000-episode one is ten copies of it joined by `tasa-dataset merge`, i.e. lerobot's own
  `aggregate_datasets`, which writes the stock writer's layout: the stock writer itself slows down as its
  dataset grows, from about 0.7 s an episode to over 10 s by episode 600 on this machine, so frames repeat
  every 100 episodes);
- "per-episode": the recorder's layout, one data and one episodes-metadata file per episode. By default it is
  made quickly from the stock dataset (compacted with a file-size limit below one episode, which gives every
  episode its own files); with `--writer` it is written episode by episode through the toolkit's
  `DatasetWriter` instead (about 0.4 s an episode here, far longer under load);
- "compacted": the per-episode dataset after `tasa-dataset compact` (lerobot's chunked layout).

They are generated once and kept in a cache folder (`$TASA_BENCH_CACHE`, default
`~/.cache/tasa-data/bench_dataset`): the stock writer takes about 0.7 s an episode on these machines, far
longer than the reads measured. Measured, alternating, medians of --repeats runs in one
process: `load_episodes(root, split=None)`, and the second `LeRobotDataset(repo_id, root=...)` open (the first
one warms the OS cache and lerobot's imports). Prints each figure and the ratio compacted / stock (goal: at
most 1.2x), the per-episode layout before compaction for reference, and `load_episodes` of the 80k frames
(goal: at most 0.5 s on a quiet machine). --quick: 100 episodes.

Generation writing (issue 18): `tasa-sim generate`'s path (`tasa_data.sim.generate.write_dataset`) for 1,000
self-touch episodes of 50 frames, with ground truth, in one run: the seconds spent simulating and the seconds
spent writing (each simulated batch of 50 committed as one group, `DatasetWriter.write_episodes`), and their
ratio (goal: writing at most 25 % of the simulation time). --quick: 100 episodes. `--generation` runs only this
part, `--no-generation` only the reads.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
os.environ.setdefault("HF_HUB_OFFLINE", "1")

from _common import parse_args, report

TASK = "self_touch"
FPS = 10
FRAMES_PER_EPISODE = 80
GENERATOR_VERSION = 1  # bump when the generated frames change
STOCK_EPISODES = 100  # episodes written by the stock writer; bigger stock datasets are copies of it, merged


def _cache_dir() -> Path:
    base = os.environ.get("TASA_BENCH_CACHE") or str(Path.home() / ".cache" / "tasa-data" / "bench_dataset")
    return Path(base) / f"v{GENERATOR_VERSION}"


def episode_frames(i: int, length: int = FRAMES_PER_EPISODE) -> dict[str, np.ndarray]:
    """Deterministic synthetic frames of episode i (the contract's features, default hand profile)."""
    from tasa_data.hand import DEFAULT_PROFILE, TIMING_STREAMS, timing_key

    rng = np.random.default_rng(i)
    p = DEFAULT_PROFILE
    state = rng.normal(size=(length, p.n_joints)).astype(np.float32)
    tick = 10**12 + i * 10**10 + np.arange(length, dtype=np.int64) * (10**9 // FPS)
    frames: dict[str, np.ndarray] = {
        "observation.state": state,
        "observation.tactile": rng.normal(scale=50.0, size=(length, p.n_tactile)).astype(np.float32),
        "action": (state + 0.01).astype(np.float32),
    }
    for k, stream in enumerate(TIMING_STREAMS):
        frames[timing_key(stream)] = (tick - k * 1_000_000).reshape(length, 1)
    return frames


def _record(i: int, length: int):
    from tasa_data.datasets.sidecar import EpisodeRecord

    return EpisodeRecord(episode_index=i, task=TASK, length=length, rig="sim", recorded_at="2026-01-01T00:00:00+00:00")


def generate_toolkit(root: Path, episodes: int) -> None:
    """Episodes written one by one through the toolkit writer (the recorder's layout); `--writer` only: about
    0.4 s an episode here, several times that on a loaded machine."""
    from tasa_data.datasets.tasks import get_task
    from tasa_data.datasets.writer import DatasetWriter

    task_string = get_task(TASK).task_string({})
    tmp = _fresh(root)
    with DatasetWriter(tmp, TASK, fps=FPS, rig="sim") as w:
        for i in range(episodes):
            w.write_episode({**episode_frames(i), "task": task_string}, _record(i, FRAMES_PER_EPISODE))
    os.rename(tmp, root)


def generate_split(root: Path, stock: Path) -> None:
    """The recorder's layout (one data and one episodes-metadata file per episode) of the stock dataset's frames,
    quickly: the stock dataset compacted with a file-size limit below one episode, so that every episode gets
    its own files, then the dataset's own limit put back."""
    from tasa_data.datasets.compact import compact_dataset

    tmp = _fresh(root)
    shutil.copytree(stock, tmp)
    info_path = tmp / "meta" / "info.json"
    info = json.loads(info_path.read_text())
    limit = info["data_files_size_in_mb"]
    info_path.write_text(json.dumps({**info, "data_files_size_in_mb": 1e-9}, indent=4))
    compact_dataset(tmp, report=lambda _line: None)
    info_path.write_text(json.dumps({**json.loads(info_path.read_text()), "data_files_size_in_mb": limit}, indent=4))
    os.rename(tmp, root)


def generate_compacted(root: Path, per_episode: Path) -> float:
    """A copy of the per-episode dataset, compacted; returns the seconds `compact_dataset` took."""
    from tasa_data.datasets.compact import compact_dataset

    tmp = _fresh(root)
    shutil.copytree(per_episode, tmp)
    t0 = time.perf_counter()
    compact_dataset(tmp, report=lambda _line: None)
    seconds = time.perf_counter() - t0
    os.rename(tmp, root)
    return seconds


def _fresh(root: Path) -> Path:
    tmp = root.with_name(root.name + ".partial")
    if tmp.exists():
        shutil.rmtree(tmp)
    return tmp


def generate_stock(root: Path, episodes: int) -> None:
    """The same frames through stock lerobot's add_frame / save_episode / finalize."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from tasa_data.datasets import sidecar
    from tasa_data.datasets.tasks import get_task
    from tasa_data.hand import DEFAULT_PROFILE

    task_string = get_task(TASK).task_string({})
    tmp = _fresh(root)
    ds = LeRobotDataset.create("local/bench_stock", FPS, features=DEFAULT_PROFILE.feature_spec(), root=tmp)
    for i in range(episodes):
        frames = episode_frames(i)
        for t in range(FRAMES_PER_EPISODE):
            ds.add_frame({**{k: v[t] for k, v in frames.items()}, "task": task_string})
        ds.save_episode()
    ds.finalize()
    sidecar.write_episodes(tmp, [_record(i, FRAMES_PER_EPISODE) for i in range(episodes)])
    sidecar.write_dataset_info(tmp, {"task": TASK, "fps": FPS, "profile": DEFAULT_PROFILE.to_dict(), "rig": "sim"})
    os.rename(tmp, root)


def generate_stock_by_merge(root: Path, base: Path, copies: int) -> None:
    """`copies` copies of the stock writer's 100-episode dataset joined by `tasa-dataset merge` (lerobot's own
    `aggregate_datasets`, which writes the stock layout: one row group per episode): the stock writer slows
    down as its dataset grows (about 0.7 s an episode at first, over 10 s by episode 600 here)."""
    from tasa_data.datasets.merge import merge

    parts = []
    for k in range(copies):
        part = root.with_name(f"{root.name}.part{k}")
        if not part.exists():
            shutil.copytree(base, part)
        parts.append(part)
    tmp = _fresh(root)
    merge(parts, tmp, report=lambda _line: None)
    for part in parts:
        shutil.rmtree(part)
    os.rename(tmp, root)


def datasets_for(episodes: int, writer: bool) -> dict[str, Path]:
    """The benchmark's datasets (generated on first use, then taken from the cache)."""
    base = _cache_dir()
    base.mkdir(parents=True, exist_ok=True)
    how = "writer" if writer else "split"
    paths = {
        "stock": base / f"stock_{episodes}",
        "per-episode": base / f"per_episode_{how}_{episodes}",
        "compacted": base / f"compacted_{how}_{episodes}",
    }
    for name, path in paths.items():
        if path.exists():
            continue
        t0 = time.perf_counter()
        print(f"generating the {name} dataset of {episodes} episodes in {path} (once) ...", flush=True)
        if name == "stock" and episodes > STOCK_EPISODES:
            generate_stock_by_merge(path, datasets_for(STOCK_EPISODES, writer)["stock"], episodes // STOCK_EPISODES)
        elif name == "stock":
            generate_stock(path, episodes)
        elif name == "per-episode" and writer:
            generate_toolkit(path, episodes)
        elif name == "per-episode":
            generate_split(path, paths["stock"])
        else:
            print(f"  compact_dataset took {generate_compacted(path, paths['per-episode']):.1f} s", flush=True)
        print(f"  done in {time.perf_counter() - t0:.0f} s", flush=True)
    return paths


def _timed(fn) -> float:
    t0 = time.perf_counter()
    fn()
    return time.perf_counter() - t0


def measure(paths: dict[str, Path], repeats: int) -> dict[tuple[str, str], float]:
    """Median seconds of load_episodes and the second LeRobotDataset open per dataset, runs alternating."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from tasa_data.datasets.loading import load_episodes

    def open_twice(root: Path) -> float:
        LeRobotDataset(f"local/{root.name}", root=root)
        return _timed(lambda: LeRobotDataset(f"local/{root.name}", root=root))

    times: dict[tuple[str, str], list[float]] = {}
    for root in paths.values():  # warm-up: OS cache, imports
        load_episodes(root, split=None)
        open_twice(root)
    for _ in range(repeats):
        for name, root in paths.items():
            times.setdefault((name, "load_episodes"), []).append(_timed(lambda r=root: load_episodes(r, split=None)))
            times.setdefault((name, "second open"), []).append(open_twice(root))
    return {k: statistics.median(v) for k, v in times.items()}


GENERATION_FRAMES = 50


def generation_figures(episodes: int) -> list[tuple[str, float | int | str, str, str]]:
    """Simulate and write `episodes` x 50-frame self-touch episodes as `tasa-sim generate` does (a fresh
    dataset in a temporary folder); the simulation and writing seconds and their ratio, measured in one run."""
    import tempfile

    from tasa_data.sim.generate import write_dataset

    load = os.getloadavg()
    with tempfile.TemporaryDirectory(prefix="bench_generation_") as tmp:
        root = Path(tmp) / "ds"
        t = write_dataset(root, TASK, episodes, steps=GENERATION_FRAMES, fps=FPS, seed=0, batch_size=50)
        data_files = len(list((root / "data").glob("*/*.parquet")))
    gen_s, write_s = t["generate_s"], t["write_s"]
    return [
        ("generation: episodes x frames", f"{episodes} x {GENERATION_FRAMES}", "", ""),
        ("generation: load average (1 min) at start", round(load[0], 2), "", ""),
        ("generation: simulation", gen_s, "s", ""),
        ("generation: writing (groups of 50)", write_s, "s", ""),
        ("generation: writing per episode", 1e3 * write_s / episodes, "ms", ""),
        ("generation: data files written", data_files, "", ""),
        ("generation: writing / simulation", 100.0 * write_s / gen_s, "%", "<= 25 %"),
    ]


def _flag(name: str) -> bool:
    if name in sys.argv:
        sys.argv.remove(name)
        return True
    return False


def _args() -> argparse.Namespace:
    writer = _flag("--writer")
    generation_only, no_generation = _flag("--generation"), _flag("--no-generation")
    args = parse_args(__doc__.splitlines()[0])
    args.writer = writer
    args.generation, args.reads = not no_generation, not generation_only
    return args


def main() -> int:
    args = _args()
    if args.generation:
        report("dataset", generation_figures(100 if args.quick else 1000), args.json)
    if not args.reads:
        return 0
    episodes = 100 if args.quick else 1000
    repeats = 3 if args.quick else 5
    paths = datasets_for(episodes, args.writer)
    load = os.getloadavg()
    med = measure(paths, repeats)
    n_files = {name: len(list((root / "data").glob("*/*.parquet"))) for name, root in paths.items()}
    frames = episodes * FRAMES_PER_EPISODE
    figures: list[tuple[str, float | int | str, str, str]] = [
        ("episodes x frames", f"{episodes} x {FRAMES_PER_EPISODE}", "", ""),
        ("load average (1 min) at start", round(load[0], 2), "", ""),
        (
            "data files: per-episode / compacted / stock",
            f"{n_files['per-episode']} / {n_files['compacted']} / {n_files['stock']}",
            "",
            "",
        ),
    ]
    for what in ("load_episodes", "second open"):
        c, s, p = med[("compacted", what)], med[("stock", what)], med[("per-episode", what)]
        figures += [
            (f"{what}: compacted", c, "s", ""),
            (f"{what}: stock writer", s, "s", ""),
            (f"{what}: compacted / stock", c / s, "x", "<= 1.2x"),
            (f"{what}: per-episode (before compact) / stock", p / s, "x", ""),
        ]
    figures.append(
        (
            f"load_episodes of {frames} frames, compacted",
            med[("compacted", "load_episodes")],
            "s",
            "<= 0.5 s quiet" if frames >= 80_000 else "",
        )
    )
    report("dataset", figures, args.json)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
