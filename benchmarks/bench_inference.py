"""select_action latency of tasa_motion rt_self at 10 Hz on one CPU thread, as a user loads and calls it.

The user's path: `TasaMotionPolicy.from_pretrained(folder)` and lerobot's `make_pre_post_processors(
policy.config, pretrained_path=folder)`, then each tick `post(policy.select_action(pre(observation)))` with
the raw observation (q_t in rad, T_t in counts, as float32 tensors). Also the bare policy
(`select_action` on an already normalised frame). Per tick: wall time (perf_counter_ns) and the thread's CPU
time (thread_time_ns), p50 / p99, torch.set_num_threads(1); goal: p99 < 2 ms end to end.

Three paths in the same run, alternating episode by episode: "before" (lerobot's stock normaliser steps and
the policy's module path, `folded_tick = False`), "plan" (the checkpoint's processors and the folded tick on
torch ops, `fast_tick = False`) and "after" (the checkpoint's processors and the buffered tick, the default).
Floors, measured in the same rounds: "empty tick" (the timing loop with nothing in it) and "spin" (a pure
Python loop calibrated to the after path's median CPU time per tick): on a loaded machine the spin's wall p99
is what the scheduler alone does to that much work, the yardstick for the after path's wall p99.
"""

from __future__ import annotations

import os
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
sys.path.insert(0, str(HERE.parent / "tests"))

from _common import parse_args, report  # noqa: E402


def make_checkpoint(folder: Path) -> Path:
    """A rt_self motion checkpoint with statistics and processors, written as tasa-train writes it."""
    import numpy as np
    from policy_data import selftouch_checkpoint

    from tasa_data.hand import DEFAULT_PROFILE
    from tasa_data.policies import checkpoints
    from tasa_data.policies.configuration_tasa_motion import TasaMotionConfig
    from tasa_data.policies.modeling_tasa_motion import TasaMotionPolicy
    from tasa_data.policies.processor_tasa_motion import make_tasa_motion_pre_post_processors
    from tasa_data.policies.training import policy_features

    p = DEFAULT_PROFILE
    lo, hi = p.joint_limits[:, 0], p.joint_limits[:, 1]
    stats: dict[str, Any] = {
        "observation.state": {"min": lo, "max": hi},
        "action": {"min": lo, "max": hi},
        "observation.tactile": {"min": np.zeros(p.n_tactile), "max": np.full(p.n_tactile, 300.0)},
    }
    st = selftouch_checkpoint(folder / "selftouch")
    cfg = TasaMotionConfig(device="cpu", push_to_hub=False, variant="rt_self", selftouch_path=str(st))

    class _Arrays:
        n_joints, n_tactile = p.n_joints, p.n_tactile

    cfg.input_features, cfg.output_features = policy_features(_Arrays())  # type: ignore[arg-type]
    policy = TasaMotionPolicy(cfg, dataset_stats=stats)
    pre, post = make_tasa_motion_pre_post_processors(cfg, dataset_stats=stats)
    return checkpoints.save_pretrained(folder / "motion", policy, pre, post)


def percentiles(lat: list[int]) -> tuple[float, float]:
    """(p50, p99) in ms of nanosecond samples."""
    lat = sorted(lat)
    return lat[len(lat) // 2] / 1e6, lat[int(0.99 * (len(lat) - 1))] / 1e6


def _spin(k: int) -> int:
    x = 0
    for i in range(k):
        x += i
    return x


def _spin_count(cpu_ns: float) -> int:
    """Iterations of `_spin` that take about cpu_ns of thread CPU time."""
    k = 20_000
    t0 = time.thread_time_ns()
    _spin(k)
    return max(1, int(k * cpu_ns / max(time.thread_time_ns() - t0, 1)))


def timed(fn: Callable[[int], object], ticks: int) -> tuple[list[int], list[int]]:
    """(wall ns, CPU ns) per call of fn(i), i = 0 .. ticks - 1, the first 20 (warm-up) left out."""
    wall, cpu = [], []
    perf, thread = time.perf_counter_ns, time.thread_time_ns
    for i in range(ticks):
        t0, c0 = perf(), thread()
        fn(i)
        c1, t1 = thread(), perf()
        wall.append(t1 - t0)
        cpu.append(c1 - c0)
    return wall[20:], cpu[20:]


def measure(folder: Path, ticks: int, reps: int) -> dict[str, tuple[list[int], list[int]]]:
    import numpy as np
    import torch
    from lerobot.policies.factory import make_pre_post_processors
    from lerobot.processor import make_default_pre_post_processors

    from tasa_data.policies.modeling_tasa_motion import TasaMotionPolicy

    policy = TasaMotionPolicy.from_pretrained(folder)
    policy.eval()
    pre, post = make_pre_post_processors(policy.config, pretrained_path=str(folder))
    sc = {"observation.state": policy.state_scaler, "observation.tactile": policy.tactile_scaler}
    sc["action"] = policy.action_scaler
    stock_pre, stock_post = make_default_pre_post_processors(
        policy.config, {k: {"min": v.min, "max": v.max} for k, v in sc.items()}
    )
    rng = np.random.default_rng(0)
    q = torch.from_numpy(rng.uniform(-0.2, 1.2, (ticks, 8)).astype(np.float32))
    tac = torch.from_numpy(rng.uniform(0, 300, (ticks, 180)).astype(np.float32))
    qn = torch.rand(ticks, 8) * 2 - 1
    tn = torch.rand(ticks, 180) * 2 - 1
    paths = (
        ("before", False, False, stock_pre, stock_post),
        ("plan", True, False, pre, post),
        ("after", True, True, pre, post),
    )
    out: dict[str, tuple[list[int], list[int]]] = {}

    def keep(name: str, res: tuple[list[int], list[int]]) -> None:
        wall, cpu = out.setdefault(name, ([], []))
        wall.extend(res[0])
        cpu.extend(res[1])

    spin_k = 0
    for _ in range(reps):  # the paths alternate, each over a fresh episode
        for when, folded, fast, p_in, p_out in paths:
            policy.folded_tick, policy.fast_tick = folded, fast

            def user_tick(i: int, p_in: Any = p_in, p_out: Any = p_out) -> object:
                return p_out(policy.select_action(p_in({"observation.state": q[i], "observation.tactile": tac[i]})))

            def bare_tick(i: int) -> object:
                return policy.select_action({"observation.state": qn[i], "observation.tactile": tn[i]})

            policy.reset()
            keep(f"end to end, {when}", timed(user_tick, ticks))
            policy.reset()
            keep(f"bare policy, {when}", timed(bare_tick, ticks))
        if not spin_k:
            spin_k = _spin_count(float(np.median(out["end to end, after"][1])))

        def empty(i: int) -> None:
            return None

        def spin(i: int, k: int = spin_k) -> int:
            return _spin(k)

        keep("floor: empty tick", timed(empty, ticks))
        keep("floor: spin", timed(spin, ticks))
    return out


def main() -> int:
    args = parse_args(__doc__.splitlines()[0])
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    import torch

    torch.set_num_threads(1)
    load_start = os.getloadavg()[0]
    with tempfile.TemporaryDirectory() as tmp:
        folder = make_checkpoint(Path(tmp))
        res = measure(folder, 400, 2 if args.quick else 6)
    figures: list[tuple[str, float | int | str, str, str]] = [
        ("torch threads", torch.get_num_threads(), "", ""),
        ("load average (1 min) at the start", load_start, "", ""),
    ]
    for name, (wall, cpu) in res.items():
        w50, w99 = percentiles(wall)
        c50, c99 = percentiles(cpu)
        goal = "goal < 2 ms" if name == "end to end, after" else ""
        figures += [
            (f"{name}: wall p50", w50, "ms", ""),
            (f"{name}: wall p99", w99, "ms", goal),
            (f"{name}: CPU p50", c50, "ms", ""),
            (f"{name}: CPU p99", c99, "ms", goal),
        ]
    figures.append(("load average (1 min) at the end", os.getloadavg()[0], "", ""))
    report("inference", figures, args.json)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
