"""Simulated rig on MuJoCo, the issue's done-means: generation speed, self-touch predictability ceiling beside the
sensor-noise ceiling, the pencil angle probe, the expert's success per training cell, and the rig's real-time factor.

  python benchmarks/bench_sim.py --part=generate --workers=2     # tasa-sim generate of 200 x 400, then the ceiling
  python benchmarks/bench_sim.py --part=expert --trials=10       # expert (DART) success per training cell
  python benchmarks/bench_sim.py --part=probe                    # pencil angle probe (first 2 s)
  python benchmarks/bench_sim.py --part=rig                      # SimRig: simulated s per CPU s of the world, and
                                                                 # each thread's CPU (the fakes' and the drivers')

Wall times depend on the machine's load (print `uptime` beside them); CPU times are one process's.
"""

from __future__ import annotations

import os
import re
import sys
import tempfile
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import numpy as np
from _common import parse_args, report

from tasa_data.datasets.tasks import get_task


def _extra(ap) -> None:
    ap.add_argument("--part", default="all", choices=["all", "generate", "ceiling", "expert", "probe", "rig"])
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--trials", type=int, default=10)
    ap.add_argument("--tasks", default="pencil,coin,clip", help="expert: the object tasks to measure")
    ap.add_argument("--episodes", type=int, default=200)
    ap.add_argument("--steps", type=int, default=0, help="expert episodes' steps (0: the task's)")
    ap.add_argument("--root", default="", help="keep the generated self-touch dataset here")


def _load_pairs(root: Path) -> list[tuple[dict, dict]]:
    from tasa_data.datasets.loading import load_episodes
    from tasa_data.datasets.sidecar import load_ground_truth

    arr = load_episodes(root, split=None)
    pairs = []
    for ep, s, n in zip(np.unique(arr.episode_index), arr.starts, arr.lengths):
        frames = {
            "observation.state": arr.state[s : s + n],
            "observation.tactile": arr.tactile[s : s + n],
            "action": arr.action[s : s + n],
        }
        pairs.append((frames, load_ground_truth(root, int(ep))))
    return pairs


def part_generate(args, figures) -> None:
    from tasa_data.sim.cli import main as sim_main

    tmp = tempfile.TemporaryDirectory()
    root = Path(args.root or tmp.name) / "sim_self_touch"
    n, steps = (20, 400) if args.quick else (args.episodes, 400)
    print("uptime:", os.popen("uptime").read().strip(), flush=True)
    t0, c0 = time.perf_counter(), os.times()
    sim_main(["generate", f"--root={root}", "--task=self_touch", f"--episodes={n}", f"--workers={args.workers}",
              "--batch_size=10", "--log_level=WARNING"])  # fmt: skip
    wall = time.perf_counter() - t0
    c1 = os.times()
    cpu = (c1.user - c0.user) + (c1.system - c0.system) + (c1.children_user - c0.children_user)
    print("uptime:", os.popen("uptime").read().strip(), flush=True)
    figures.append((f"tasa-sim generate {n} x {steps} self-touch, {args.workers} workers", wall, "s wall", "<= 300"))
    figures.append(("generate frames/s (wall)", n * steps / wall, "frames/s", ""))
    figures.append(("generate CPU (all processes)", cpu, "s CPU", ""))
    part_ceiling(args, figures, root)
    tmp.cleanup()


def part_ceiling(args, figures, root: Path | None = None) -> None:
    from tasa_data.sim.learnability import learnability

    root = Path(root or Path(args.root) / "sim_self_touch")
    pairs = _load_pairs(root)
    share = float(np.mean(np.concatenate([g["contact"].any(-1) for _, g in pairs])))
    figures.append(("self-contact share of frames", share, "", ""))
    n_test = max(4, len(pairs) // 5)
    t0 = time.perf_counter()
    out = learnability(pairs[:-n_test], pairs[-n_test:], chunk=256)
    figures.append(("learnability fit+predict", time.perf_counter() - t0, "s", ""))
    for key, value in out.items():
        figures.append((f"self-touch {key}", value, "", ">= 0.95" if key.startswith("ceiling_") else ""))


def part_expert(args, figures) -> None:
    import concurrent.futures
    import multiprocessing

    from tasa_data.sim.generate import generate_batch

    trials = 2 if args.quick else args.trials
    print("uptime:", os.popen("uptime").read().strip(), flush=True)
    total = wins_all = 0
    for task in args.tasks.split(","):
        spec = get_task(task)
        cells = [c for c in spec.conditions() if spec.split(c) == "train"]
        jobs = [(task, [2000 + k], [c]) for c in cells for k in range(trials)]
        steps = args.steps or None
        ctx = multiprocessing.get_context("spawn")
        with concurrent.futures.ProcessPoolExecutor(args.workers, mp_context=ctx) as ex:
            futs = [ex.submit(generate_batch, t, s, c, "default", steps=steps) for t, s, c in jobs]
            res = [f.result()[0] for f in futs]
        for c in cells:
            wins = [bool(e.success) for e in res if e.condition == c]
            figures.append((f"expert {task} {spec.condition_label(c)}", f"{sum(wins)}/{len(wins)}", "", ">= 90 %"))
            print(f"expert {task} {spec.condition_label(c)}: {sum(wins)}/{len(wins)}", flush=True)
            total += len(wins)
            wins_all += sum(wins)
        print(f"{task} done", flush=True)
    figures.append(("expert success, all training cells", wins_all / max(total, 1), "share", ">= 0.9"))
    print("uptime:", os.popen("uptime").read().strip(), flush=True)


def part_probe(args, figures) -> None:
    from tasa_data.sim.generate import generate_batch
    from tasa_data.sim.learnability import perceivability

    seeds = range(3 if args.quick else 6)
    for task, axis in (("pencil", "angle"), ("coin", "slot"), ("clip", "position")):
        spec = get_task(task)
        cells = [c for c in spec.conditions() if spec.split(c) == "train"]
        conds = [c for c in cells for _ in seeds]
        all_seeds = [3000 + s for _ in cells for s in seeds]
        # The coin's expert feels for the slot first: its side shows only after the rim meets an end (2-6 s, later
        # where the search across the slot takes several tries).
        eps = generate_batch(task, all_seeds, conds, steps=100 if task == "coin" else 20)
        pairs = [(e.frames, e.ground_truth) for e in eps]
        labels = [c[axis] for c in conds]
        probes = (("tactile+joints 2 s", {}), ("tactile 2 s", {"joints": False}), ("first frame", {"seconds": 0.1}))
        if task == "coin":
            for sec in (6.0, 10.0):
                probes += ((f"tactile+joints {sec:.0f} s", {"seconds": sec}),)
                probes += ((f"tactile {sec:.0f} s", {"seconds": sec, "joints": False}),)
        for name, kw in probes:
            acc = perceivability(pairs, labels, groups=all_seeds, **kw)
            figures.append((f"probe {task} {axis}: {name}", acc, "accuracy", ">= 0.8" if task == "pencil" else ""))


def _thread_cpu() -> dict[str, float]:
    """CPU s of each live thread of this process, by name (websockets' `Thread-N (fn)` as fn; one name's summed)."""
    out: dict[str, float] = {}
    for th in threading.enumerate():
        if th.ident is None:
            continue
        try:
            cpu = time.clock_gettime(time.pthread_getcpuclockid(th.ident))
        except (OSError, AttributeError):  # it ended meanwhile, or the platform has no per-thread clock
            continue
        name = re.sub(r"^Thread-\d+ \((.*)\)$", r"\1", th.name)
        out[name] = out.get(name, 0.0) + cpu
    return out


def part_rig(args, figures) -> None:
    from tasa_data.drivers.allegro.driver import AllegroHand
    from tasa_data.drivers.dynamixel.driver import DynamixelLeader
    from tasa_data.drivers.xela.driver import XelaStream
    from tasa_data.sim.rig import SimRig

    dur = 5.0 if args.quick else 20.0
    for task, cond in (("self_touch", None), ("pencil", {"diameter": 1.3, "angle": 0})):
        print("uptime:", os.popen("uptime").read().strip(), flush=True)
        with SimRig(task=task, condition=cond, seed=3) as rig:
            leader = DynamixelLeader(rig.leader_config(), serial=rig.leader_serial())
            with leader, AllegroHand(rig.allegro_config()) as hand, XelaStream(rig.xela_config()):
                # A fresh trial once the hand's PD loop runs, as the recorder starts each episode: the grip built with
                # the rig went limp while no driver commanded the hand.
                rig.reset_episode(seed=3)
                cpu0, t0 = _thread_cpu(), time.monotonic()
                while time.monotonic() - t0 < dur:
                    ft = leader.follower_targets()
                    if ft is not None:
                        hand.set_targets(ft[0])
                    time.sleep(0.01)
                cpu1, wall = _thread_cpu(), time.monotonic() - t0
                st = rig.stats()
                figures.append((f"SimRig {task}: simulated / wall", st["sim_s"] / st["wall_s"], "", "~1 (real time)"))
                figures.append((f"SimRig {task}: real-time factor (sim s per world CPU s)", st["realtime_factor"],
                                "x", ">= 3"))  # fmt: skip
                if task != "self_touch":
                    figures.append((f"SimRig {task}: expert at the leader succeeded", str(rig.success()), "", ""))
                # Where the CPU goes, thread by thread: the world's (allegro-sim steps it, sim-world reads it out and
                # runs the expert), the fakes' wire work (xela-fake-*, sock_handler, sim-leader) and the drivers
                # reading them here (leader-reader, allegro-pd's host side, xela-client, recv_events: both ends').
                used = {k: v - cpu0.get(k, 0.0) for k, v in cpu1.items()}
                for name, cpu in sorted(used.items(), key=lambda kv: -kv[1]):
                    if cpu >= 0.005 * wall:
                        figures.append((f"SimRig {task}: thread {name}", 100.0 * cpu / wall, "% of a core", ""))


def main() -> None:
    args = parse_args(__doc__, _extra)
    figures: list = []
    parts = ["generate", "probe", "expert", "rig"] if args.part == "all" else [args.part]
    for part in parts:
        parts_by_name = {"generate": part_generate, "ceiling": part_ceiling, "expert": part_expert,
                         "probe": part_probe, "rig": part_rig}  # fmt: skip
        parts_by_name[part](args, figures)
    report("sim", figures, args.json)


if __name__ == "__main__":
    main()
