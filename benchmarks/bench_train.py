"""Training throughput: tasa-train selftouch vs stock lerobot-train on the same generated dataset.

Also: the dataset-to-array load time, the projected wall time of the paper's full schedules on this machine
(phase 1: 200 episodes x 400 steps, batch 100, 20,000 epochs; phase 2: batch 300 sequences, 6,000 epochs),
and select_action latency of tasa_motion rt_self. All figures from this one run; CPU unless a GPU is visible.
"""

from __future__ import annotations

import os
import re
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
sys.path.insert(0, str(HERE.parent / "tests"))

from _common import parse_args, report  # noqa: E402

PHASE1_SAMPLES = 200 * 400 * 20_000  # 1.6e9
PHASE2_EPOCHS, PHASE2_BATCH, PHASE2_TICKS = 6_000, 300, 400


def lerobot_train_rate(root: Path, workdir: Path, steps: int, workers: int) -> float:
    """samples/s of stock lerobot-train's last log window (its own smp/s figure), OMP_NUM_THREADS=1."""
    out = workdir / f"lerobot_w{workers}"
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "WANDB_MODE": "disabled", "OMP_NUM_THREADS": "1"}
    cmd = [
        str(Path(sys.executable).parent / "lerobot-train"),
        "--policy.discover_packages_path=tasa_data.policies",
        "--policy.type=tasa_selftouch",
        "--dataset.repo_id=local/bench",
        f"--dataset.root={root}",
        "--policy.push_to_hub=false",
        "--policy.device=cpu",
        f"--steps={steps}",
        "--batch_size=100",
        f"--num_workers={workers}",
        f"--log_freq={steps // 2}",
        f"--save_freq={steps}",
        "--wandb.enable=false",
        f"--output_dir={out}",
    ]
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True, cwd=workdir, timeout=600)
    rates = re.findall(r"smp/s:(\d+)", proc.stdout + proc.stderr)
    if proc.returncode != 0 or not rates:
        print((proc.stdout + proc.stderr)[-2000:])
        raise RuntimeError(f"lerobot-train (num_workers={workers}) failed")
    return float(rates[-1])


def tasa_train_rate(root: Path, workdir: Path, name: str, epochs: int, compile_: bool) -> dict:
    from tasa_data.policies.configuration_tasa_selftouch import TasaSelftouchConfig
    from tasa_data.policies.training import RunOptions, train_selftouch

    opts = RunOptions(
        dataset_root=root,
        output_dir=workdir / name,
        epochs=epochs,
        batch_size=100,
        lr=1e-3,
        device="auto",
        compile=compile_,
        progress=False,
        threads=1,
        steps_per_call=10 if compile_ else 25,
    )
    return train_selftouch(opts, TasaSelftouchConfig(device="cpu", push_to_hub=False))


def motion_step_seconds(ticks: int, batch: int, steps: int) -> float:
    """Seconds per training step of rt_self (closed-loop self-touch) on random sequences."""
    import torch
    from policy_data import selftouch_checkpoint

    from tasa_data.policies.configuration_tasa_motion import TasaMotionConfig
    from tasa_data.policies.modeling_tasa_motion import TasaMotionPolicy

    with tempfile.TemporaryDirectory() as d:
        cfg = TasaMotionConfig(device="cpu", variant="rt_self", selftouch_path=str(selftouch_checkpoint(Path(d))))
        policy = TasaMotionPolicy(cfg).train()
    opt = torch.optim.Adam(policy.get_optim_params(), lr=1e-3, fused=True)
    b = {
        "observation.state": torch.rand(batch, ticks, 8) * 2 - 1,
        "observation.tactile": torch.rand(batch, ticks, 180) * 2 - 1,
        "action": torch.rand(batch, ticks + 1, 8) * 2 - 1,
    }
    times = []
    for _ in range(steps + 1):
        t0 = time.perf_counter()
        loss, _ = policy.forward(b)
        opt.zero_grad()
        loss.backward()
        opt.step()
        times.append(time.perf_counter() - t0)
    return statistics.median(times[1:])


def select_action_latency(n: int) -> tuple[float, float]:
    import torch
    from policy_data import selftouch_checkpoint

    from tasa_data.policies.configuration_tasa_motion import TasaMotionConfig
    from tasa_data.policies.modeling_tasa_motion import TasaMotionPolicy

    with tempfile.TemporaryDirectory() as d:
        cfg = TasaMotionConfig(device="cpu", variant="rt_self", selftouch_path=str(selftouch_checkpoint(Path(d))))
        policy = TasaMotionPolicy(cfg).eval()
    frame = {"observation.state": torch.zeros(1, 8), "observation.tactile": torch.zeros(1, 180)}
    lat = []
    with torch.inference_mode():
        for i in range(n + 50):
            t0 = time.perf_counter()
            policy.select_action(frame)
            if i >= 50:
                lat.append(time.perf_counter() - t0)
    lat.sort()
    return lat[len(lat) // 2] * 1e3, lat[int(0.99 * (len(lat) - 1))] * 1e3


def main() -> int:
    args = parse_args(__doc__.splitlines()[0])
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    import torch
    from policy_data import write_dataset

    from tasa_data.datasets.loading import load_episodes

    torch.set_num_threads(1)
    n_eps, length = (10, 100) if args.quick else (40, 250)
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        root = write_dataset(work / "bench", n_episodes=n_eps, length=length, test_every=10)
        loads = []
        for _ in range(3):
            t0 = time.perf_counter()
            arrays = load_episodes(root, split="train")
            loads.append(time.perf_counter() - t0)
        load_s = min(loads)
        frames = arrays.num_frames

        epochs = 3 if args.quick else 20
        eager = tasa_train_rate(root, work, "eager", epochs, compile_=False)
        # Compiling takes minutes on a loaded 2-core machine: opt in with TASA_BENCH_COMPILE=1.
        want_compiled = os.environ.get("TASA_BENCH_COMPILE") == "1"
        compiled = tasa_train_rate(root, work, "compiled", epochs, compile_=True) if want_compiled else None
        steps = 100 if args.quick else 400
        lr_rates = {w: lerobot_train_rate(root, work, steps, w) for w in (0, 2)}
        m_ticks = 20 if args.quick else 40
        m_step = motion_step_seconds(m_ticks, PHASE2_BATCH, 1 if args.quick else 2)
        p50, p99 = select_action_latency(300 if args.quick else 2000)

    device = "cuda" if torch.cuda.is_available() else "cpu"
    best_lr = max(lr_rates.values())
    best_tasa = max(eager["samples_per_s"], compiled["samples_per_s"] if compiled else 0.0)
    where = "measured on GPU" if device == "cuda" else "projected from CPU"
    phase2_h = PHASE2_EPOCHS * m_step * (PHASE2_TICKS / m_ticks) / 3600
    figures = [
        ("dataset frames (train split)", frames, "frames", ""),
        ("dataset -> arrays load time", load_s, "s", f"{frames / load_s:,.0f} frames/s"),
        ("lerobot-train, num_workers=0, OMP=1", lr_rates[0], "samples/s", ""),
        ("lerobot-train, num_workers=2, OMP=1", lr_rates[2], "samples/s", ""),
        ("tasa-train selftouch (fused, eager)", eager["samples_per_s"], "samples/s", ""),
    ]
    if compiled:
        figures.append(("tasa-train selftouch (fused, compiled)", compiled["samples_per_s"], "samples/s", ""))
    figures += [
        ("speed-up vs best lerobot-train", best_tasa / best_lr, "x", "goal >= 20x"),
        (f"phase 1 full schedule ({where}, {device})", PHASE1_SAMPLES / best_tasa / 3600, "h", "goal <= 1 h on a GPU"),
        ("phase 1 full schedule with lerobot-train", PHASE1_SAMPLES / best_lr / 3600, "h", ""),
        (f"phase 2 step, rt_self, batch 300 x {m_ticks} ticks", m_step, "s", ""),
        (f"phase 2 full schedule ({where}; 1 step/epoch of 300 x 400)", phase2_h, "h", "upper bound"),
        ("select_action rt_self p50 (CPU)", p50, "ms", ""),
        ("select_action rt_self p99 (CPU)", p99, "ms", "goal < 2 ms"),
    ]
    report("train", figures, args.json)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
