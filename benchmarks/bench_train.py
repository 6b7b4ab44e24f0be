"""Training throughput: tasa-train selftouch vs a plain eager in-memory PyTorch loop (and stock lerobot-train).

Side by side in one run, alternating, ratios of medians (the machine is shared and noisy: only ratios count):
- phase 1: tasa-train selftouch's samples/s vs the plain loop below (standard nn.Module FCN of Table I,
  torch.optim.Adam, MSE, batch 100, the frames as tensors in memory, no DataLoader); goal >= 3x on CPU; both
  the eager step (what runs under 50 million samples) and, on CPU, the compiled one (what --compile=auto runs on
  long runs such as the paper's schedule; --compile-steps per call; its one-off build is timed apart, and the
  kernels go to a cache private to this process unless TORCHINDUCTOR_CACHE_DIR is set);
- tasa-train start-up: process launch to the first training step (imports, dataset load, build); goal <= 5 s
  on a quiet machine;
- phase 2: seconds per epoch of rt_self (closed-loop predicted self-touch) vs rt_only; goal <= 2x;
- stock lerobot-train on tasa_selftouch (pairing prev: one frame per item, num_workers=0, OMP_NUM_THREADS=1), its
  own smp/s figure, and tasa-train's ratio to it (skip with --no-lerobot);
- the projected paper schedules (phase 1: 20,000 epochs over 200 x 400 frames, batch 100; phase 2: batch 300
  sequences of 400 ticks, 6,000 epochs).

`--device cuda` runs tasa-train on the GPU (whole-step CUDA graphs) and prints its samples/s and the projected
phase-1 schedule; the plain loop then runs on the same GPU. select_action latency: bench_inference.py.
"""

from __future__ import annotations

import json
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


def plain_loop_rate(X, Y, epochs: int, batch: int = 100, seed: int = 0) -> float:
    """samples/s of the plain eager loop: nn.Sequential (Table I), Adam, MSE, index batches of in-memory tensors."""
    import torch
    from torch import nn

    torch.manual_seed(seed)
    model = nn.Sequential(
        nn.Linear(X.shape[1], 64), nn.GELU(), nn.Dropout(0.2),
        nn.Linear(64, 128), nn.GELU(), nn.Dropout(0.2),
        nn.Linear(128, 64), nn.GELU(),
        nn.Linear(64, Y.shape[1]), nn.GELU(),
    ).to(X.device)  # fmt: skip
    opt = torch.optim.Adam(model.parameters(), lr=1e-3)
    n = X.shape[0]
    steps = n // batch
    done = 0
    sync = torch.cuda.synchronize if X.device.type == "cuda" else (lambda: None)
    sync()
    t0 = time.perf_counter()
    for _ in range(epochs):
        perm = torch.randperm(n, device=X.device)
        for s in range(steps):
            rows = perm[s * batch : (s + 1) * batch]
            loss = nn.functional.mse_loss(model(X[rows]), Y[rows])
            opt.zero_grad()
            loss.backward()
            opt.step()
            done += batch
    sync()
    return done / (time.perf_counter() - t0)


def tasa_train_run(
    root: Path, out: Path, epochs: int, device: str, compile: bool = False, steps_per_call: int = 25
) -> dict:
    """tasa-train selftouch in this process (its own samples/s over its training loop, compile time excluded)."""
    from tasa_data.policies.configuration_tasa_selftouch import TasaSelftouchConfig
    from tasa_data.policies.training import RunOptions, train_selftouch

    opts = RunOptions(
        dataset_root=root,
        output_dir=out,
        epochs=epochs,
        batch_size=100,
        lr=1e-3,
        device=device,
        progress=False,
        threads=1,
        val_split=None,
        compile=compile,
        steps_per_call=steps_per_call,
    )
    return train_selftouch(opts, TasaSelftouchConfig(device="cpu", push_to_hub=False))


def startup_seconds(root: Path, out: Path, device: str) -> dict:
    """A fresh `tasa-train selftouch` process: launch to the first training step, and its dataset load."""
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "OMP_NUM_THREADS": "1"}
    cmd = [
        sys.executable, "-m", "tasa_data.policies.train_cli", "selftouch", f"--dataset.root={root}",
        f"--output_dir={out}", "--epochs=1", "--progress=false", f"--device={device}", "--dataset.val_split=none",
    ]  # fmt: skip
    t0 = time.time()
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=600)
    total = time.time() - t0
    if proc.returncode != 0:
        print(proc.stderr[-2000:])
        raise RuntimeError("tasa-train selftouch failed")
    m = json.loads((out / "metrics.json").read_text())
    return {
        "first_step_s": m["first_step_at"] - t0,
        "first_step_cpu_s": m["first_step_cpu_s"],
        "load_s": m["dataset_load_s"],
        "total_s": total,
    }


def import_seconds(modules: str) -> tuple[float, bool]:
    """A fresh interpreter importing `modules` (comma-separated): seconds, and whether lerobot got imported."""
    code = f"import sys, time; t=time.perf_counter(); import {modules}; "
    code += "print(time.perf_counter()-t, any(m.split('.')[0] == 'lerobot' for m in sys.modules))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    secs, lerobot = out.strip().splitlines()[-1].split()
    return float(secs), lerobot == "True"


# What tasa-train selftouch imports before its first step, and what it imported before (the lerobot config and
# policy modules, which pull in lerobot.policies, torchvision and torch._dynamo).
FIRST_STEP_IMPORTS = "tasa_data.policies.train_cli, tasa_data.policies.training, tasa_data.policies.fused_fcn"
OLD_FIRST_STEP_IMPORTS = FIRST_STEP_IMPORTS + ", tasa_data.policies.modeling_tasa_selftouch"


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


def motion_policy(variant: str, st_dir: Path, device: str):
    from tasa_data.policies.configuration_tasa_motion import TasaMotionConfig
    from tasa_data.policies.modeling_tasa_motion import TasaMotionPolicy

    cfg = TasaMotionConfig(device="cpu", variant=variant, selftouch_path=None if variant == "rt_only" else str(st_dir))
    return TasaMotionPolicy(cfg).to(device).train()


def motion_epoch_seconds(policy, batch: int, ticks: int, reps: int, device: str) -> float:
    """Median seconds of one training step (one epoch of `batch` sequences) on random sequences."""
    import torch

    opt = torch.optim.Adam(policy.get_optim_params(), lr=1e-3, fused=True)
    b = {
        "observation.state": torch.rand(batch, ticks, 8, device=device) * 2 - 1,
        "observation.tactile": torch.rand(batch, ticks, 180, device=device) * 2 - 1,
        "action": torch.rand(batch, ticks, 8, device=device) * 2 - 1,
    }
    times = []
    for _ in range(reps + 1):
        t0 = time.perf_counter()
        loss = policy.loss_terms(b)[0]
        opt.zero_grad()
        loss.backward()
        opt.step()
        float(loss.detach())
        times.append(time.perf_counter() - t0)
    return statistics.median(times[1:])


def main() -> int:
    def extra(ap) -> None:
        ap.add_argument("--device", default="cpu", help="cpu or cuda (tasa-train and the plain loop)")
        ap.add_argument(
            "--no-lerobot", dest="lerobot", action="store_false", help="skip stock lerobot-train (default: run it)"
        )
        ap.add_argument("--episodes", type=int, default=0, help="generated episodes (default 12; quick 6)")
        ap.add_argument("--length", type=int, default=0, help="frames per episode (default 200; quick 100)")
        ap.add_argument("--epochs", type=int, default=0, help="epochs per timed run (default 30; quick 3)")
        ap.add_argument(
            "--compile-steps",
            type=int,
            default=25,
            help="also time tasa-train --compile=true with this --steps_per_call (0: skip; CPU only)",
        )

    args = parse_args(__doc__.splitlines()[0], extra)
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    import torch
    from policy_data import selftouch_checkpoint, write_dataset

    from tasa_data.datasets.loading import load_episodes
    from tasa_data.policies.scaling import minmax_stats
    from tasa_data.policies.training import selftouch_tensors

    device = args.device
    if device.startswith("cuda") and not torch.cuda.is_available():
        print("--device cuda: no CUDA GPU visible here; nothing to measure")
        return 2
    torch.set_num_threads(1)
    n_eps = args.episodes or (6 if args.quick else 12)
    length = args.length or (100 if args.quick else 200)
    reps = 2 if args.quick else 3
    epochs = args.epochs or (3 if args.quick else 30)
    figures: list[tuple[str, float | int | str, str, str]] = []
    try:
        figures.append(("load average (1 min) at the start", os.getloadavg()[0], "", ""))
    except OSError:
        pass
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        root = write_dataset(work / "bench", n_episodes=n_eps, length=length, test_every=0)
        arrays = load_episodes(root, split=None)
        stats = {
            "observation.state": minmax_stats(arrays.state),
            "observation.tactile": minmax_stats(arrays.tactile),
            "action": minmax_stats(arrays.action),
        }
        X, Y = selftouch_tensors(arrays, stats, "prev", "state", torch.device(device))
        frames = arrays.num_frames

        ck = args.compile_steps if device == "cpu" else 0
        compile_s = compiled_ok = None
        if ck:  # the first compiled run builds the kernels (kept out of its samples/s); later runs reuse them
            m = tasa_train_run(root, work / "compile", 1, device, compile=True, steps_per_call=ck)
            compile_s, compiled_ok = m["compile_s"], m["compiled"]
            print(f"  compile ({ck} steps per call): {compile_s:.1f} s, compiled: {compiled_ok}", flush=True)
        plain, tasa, ratios, comp, comp_ratios = [], [], [], [], []
        for r in range(reps):  # alternating: plain loop, tasa-train, tasa-train --compile, plain loop, ...
            p = plain_loop_rate(X, Y, epochs)
            t = tasa_train_run(root, work / f"tasa{r}", epochs, device)["samples_per_s"]
            plain.append(p)
            tasa.append(t)
            ratios.append(t / p)
            line = f"  round {r}: plain loop {p:,.0f} samples/s, tasa-train {t:,.0f} samples/s ({t / p:.2f}x)"
            if ck:
                c = tasa_train_run(root, work / f"comp{r}", epochs, device, True, ck)["samples_per_s"]
                comp.append(c)
                comp_ratios.append(c / p)
                line += f", tasa-train --compile {c:,.0f} samples/s ({c / p:.2f}x)"
            print(line, flush=True)
        starts = [startup_seconds(root, work / f"start{r}", device) for r in range(reps)]
        imports = [(import_seconds(FIRST_STEP_IMPORTS), import_seconds(OLD_FIRST_STEP_IMPORTS)) for _ in range(reps)]
        imp = statistics.median(new[0] for new, _ in imports)
        imp_old = statistics.median(old[0] for _, old in imports)
        lerobot_first = any(new[1] for new, _ in imports)

        with tempfile.TemporaryDirectory() as d:
            st_dir = selftouch_checkpoint(Path(d))
            m_ticks = 20 if args.quick else 40
            m_batch = 60 if args.quick else PHASE2_BATCH
            pols = {v: motion_policy(v, st_dir, device) for v in ("rt_only", "rt_self")}
        m_times: dict[str, list[float]] = {"rt_only": [], "rt_self": []}
        for _ in range(reps):
            for v in ("rt_only", "rt_self"):
                m_times[v].append(motion_epoch_seconds(pols[v], m_batch, m_ticks, 2, device))
        lr_rate = lerobot_train_rate(root, work, 100 if args.quick else 300, 0) if args.lerobot else None

    best = statistics.median(tasa)
    # The paper's schedule (1.6e9 samples) runs compiled on CPU under --compile=auto (its build: minutes, not hours).
    schedule_rate = statistics.median(comp) if ck and compiled_ok else best
    where = "measured on GPU" if device.startswith("cuda") else "projected from CPU"
    m_only, m_self = statistics.median(m_times["rt_only"]), statistics.median(m_times["rt_self"])
    figures += [
        ("dataset frames", frames, "frames", ""),
        (f"plain eager loop ({device}, median)", statistics.median(plain), "samples/s", ""),
        (f"tasa-train selftouch, eager step ({device}, median)", best, "samples/s", "runs under 50M samples"),
        ("tasa-train eager / plain loop (median of ratios)", statistics.median(ratios), "x", ""),
    ]  # fmt: skip
    if ck:
        figures += [
            (f"tasa-train selftouch, compiled, {ck} steps per call ({device}, median)", statistics.median(comp),
             "samples/s", "--compile=auto on long runs" if compiled_ok else "compile FAILED: eager fallback"),
            ("tasa-train compiled / plain loop (median of ratios)", statistics.median(comp_ratios), "x",
             "goal >= 3x on CPU"),
            ("  its compile time (first call, one process)", compile_s or 0.0, "s", "not in samples/s"),
        ]  # fmt: skip
    figures += [
        ("tasa-train start-up: launch to first step", statistics.median(s["first_step_s"] for s in starts), "s",
         "goal <= 5 s quiet"),
        ("  its CPU seconds (the process's own: ~ a quiet machine's wall time)",
         statistics.median(s["first_step_cpu_s"] for s in starts), "s", "goal <= 5 s"),
        ("  of which imports (fresh interpreter)", imp, "s", "lerobot imported: " + ("yes" if lerobot_first else "no")),
        ("  imports with lerobot's policy modules (before)", imp_old, "s", "same run, alternating"),
        ("tasa-train run of 1 epoch: launch to exit", statistics.median(s["total_s"] for s in starts), "s",
         "lerobot loads at the first checkpoint"),
        ("  of which dataset load", statistics.median(s["load_s"] for s in starts), "s", ""),
        (f"phase 1 paper schedule ({where}, {device}{', compiled' if schedule_rate != best else ''})",
         PHASE1_SAMPLES / schedule_rate / 3600, "h", "goal < 1 h on a GPU"),
        (f"phase 2 epoch rt_only ({m_batch} x {m_ticks} ticks)", m_only, "s", ""),
        (f"phase 2 epoch rt_self ({m_batch} x {m_ticks} ticks)", m_self, "s", ""),
        ("rt_self / rt_only per epoch", m_self / m_only, "x", "goal <= 2x"),
        (f"phase 2 paper schedule rt_self ({where})",
         PHASE2_EPOCHS * m_self * (PHASE2_BATCH / m_batch) * (PHASE2_TICKS / m_ticks) / 3600, "h", "upper bound"),
    ]  # fmt: skip
    if lr_rate is not None:
        figures += [
            ("stock lerobot-train, pairing prev, num_workers=0", lr_rate, "samples/s", ""),
            ("tasa-train / stock lerobot-train", best / lr_rate, "x", ""),
        ]
    try:
        load = os.getloadavg()[0]
        figures.append(("load average (1 min) at the end", load, "", ""))
    except OSError:
        pass
    report("train", figures, args.json)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
