"""Simulated rig: batch generation speed (simulate vs write), contact share, learnability vs ceiling, step cost."""

from __future__ import annotations

import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import numpy as np
from _common import parse_args, report

from tasa_data.sim.generate import generate_batch, write_dataset
from tasa_data.sim.learnability import learnability
from tasa_data.sim.world import World


def main() -> None:
    args = parse_args(__doc__)
    n_eps, steps = (40, 400) if args.quick else (200, 400)
    figures = []

    # 1. Simulation alone (no writer), the paper's self-touch dataset size.
    t0 = time.perf_counter()
    eps = []
    for start in range(0, n_eps, 50):
        eps += generate_batch("self_touch", list(range(start, min(n_eps, start + 50))), steps=steps)
    sim_s = time.perf_counter() - t0
    frames = n_eps * steps
    figures.append((f"simulate {n_eps} self-touch episodes x {steps} steps", sim_s, "s", "a few minutes for 200 x 400"))
    figures.append(("simulated frames per second", frames / sim_s, "frames/s", ""))
    share = float(np.mean(np.concatenate([e.ground_truth["contact"].any(-1) for e in eps])))
    figures.append(("self-contact share of frames", share, "", "about 0.4-0.6"))

    # 2. Learnability: k-NN from [q, q_cmd] on held-out episodes, beside the noiseless ceiling.
    pairs = [(e.frames, e.ground_truth) for e in eps]
    n_test = max(4, len(pairs) // 10)
    n_train = min(len(pairs) - n_test, 60)  # k-NN cost grows with the training set
    out = learnability(pairs[:n_train], pairs[-n_test:])
    for key in ("r_index_tip", "ceiling_index_tip", "r_thumb_tip", "ceiling_thumb_tip", "chance"):
        figures.append((f"learnability {key}", out[key], "Pearson r", "r clearly above chance, below ceiling"))

    # 3. Writing through DatasetWriter (someone else's code; timed separately) on a smaller run.
    n_write = 10 if args.quick else 40
    with tempfile.TemporaryDirectory() as tmp:
        t = write_dataset(Path(tmp) / "sim_self_touch", "self_touch", n_write, steps=steps, batch_size=n_write)
    figures.append((f"write {n_write} episodes: simulate part", t["generate_s"], "s", ""))
    figures.append((f"write {n_write} episodes: DatasetWriter part", t["write_s"], "s", ""))
    est = sim_s + t["write_s"] / n_write * n_eps
    figures.append((f"estimated generate+write {n_eps} x {steps}", est, "s", "a few minutes"))

    # 4. One world step for a single rig (the real-time path's cost) vs a batch of 50.
    for batch in (1, 50):
        w = World(batch)
        w.reset()
        n = 400
        t0 = time.perf_counter()
        for _ in range(n):
            w.step()
        per = (time.perf_counter() - t0) / n
        figures.append((f"world step, batch {batch}", per * 1e6, "us", "B=1 well under the 5 ms step"))
    report("sim", figures, args.json)


if __name__ == "__main__":
    main()
