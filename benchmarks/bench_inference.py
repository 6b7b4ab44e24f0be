"""select_action latency of tasa_motion rt_self at 10 Hz on one CPU thread, as a user loads and calls it.

The user's path: `TasaMotionPolicy.from_pretrained(folder)` and lerobot's `make_pre_post_processors(
policy.config, pretrained_path=folder)`, then each tick `post(policy.select_action(pre(observation)))` with
the raw observation (q_t in rad, T_t in counts, as float32 tensors). Also the bare policy
(`select_action` on an already normalised frame). p50 / p99 over many ticks, torch.set_num_threads(1);
goal: p99 < 2 ms end to end.

"before" in the same run, alternating with "after": lerobot's stock normaliser steps (the processors
before processor_steps.py) and the policy's module path (`folded_tick = False`, the tick before the
folded plan); "after": the checkpoint's own processors and the folded tick.
"""

from __future__ import annotations

import os
import sys
import tempfile
import time
from pathlib import Path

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
    stats = {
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


def percentiles(lat: list[float]) -> tuple[float, float]:
    lat = sorted(lat)
    return lat[len(lat) // 2] * 1e3, lat[int(0.99 * (len(lat) - 1))] * 1e3


def measure(folder: Path, ticks: int, reps: int) -> dict[str, tuple[float, float]]:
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
    out: dict[str, list[float]] = {}
    for _ in range(reps):  # alternating before / after, each over a fresh episode
        for when, folded, (p_in, p_out) in (("before", False, (stock_pre, stock_post)), ("after", True, (pre, post))):
            policy.folded_tick = folded
            lat = []
            policy.reset()
            for i in range(ticks):
                t0 = time.perf_counter()
                action = p_out(policy.select_action(p_in({"observation.state": q[i], "observation.tactile": tac[i]})))
                lat.append(time.perf_counter() - t0)
            assert action.shape[-1] == 8
            out.setdefault(f"end to end, {when}", []).extend(lat[20:])
            lat = []
            policy.reset()
            for i in range(ticks):
                t0 = time.perf_counter()
                policy.select_action({"observation.state": qn[i], "observation.tactile": tn[i]})
                lat.append(time.perf_counter() - t0)
            out.setdefault(f"bare policy, {when}", []).extend(lat[20:])
    return {k: percentiles(v) for k, v in out.items()}


def main() -> int:
    args = parse_args(__doc__.splitlines()[0])
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    import torch

    torch.set_num_threads(1)
    with tempfile.TemporaryDirectory() as tmp:
        folder = make_checkpoint(Path(tmp))
        res = measure(folder, 400, 2 if args.quick else 6)
    figures: list[tuple[str, float | int | str, str, str]] = []
    for name, (p50, p99) in res.items():
        figures.append((f"rt_self {name} p50", p50, "ms", ""))
        goal = "goal < 2 ms" if name == "end to end, after" else ""
        figures.append((f"rt_self {name} p99", p99, "ms", goal))
    try:
        figures.append(("load average (1 min) at the end", os.getloadavg()[0], "", ""))
    except OSError:
        pass
    report("inference", figures, args.json)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
