"""`make demo` in its quick form produces every artifact of the full pipeline."""

import pytest

from tasa_data.demo import DemoPlan, DemoStepError, run


@pytest.mark.e2e
def test_quick_demo_writes_every_artifact(tmp_path, host_floor):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    try:
        plan = run(DemoPlan.quick(tmp_path / "demo"))
    except DemoStepError as e:  # the recording step on a starved host: the simulated devices fell behind
        host_floor.excuse("a demo step failed", str(e))
        raise
    arts = plan.results["artifacts"]
    for name in (
        "self-touch figure",
        "self-touch metrics",
        "success table",
        "success table figure",
        "PCA figure",
        "PCA scores",
        "Rerun recording",
        "report",
        "all numbers",
    ):
        assert arts.files[name].exists(), name
        assert arts.files[name].stat().st_size > 0, name
    for name in ("self_touch", "pencil"):
        ds = LeRobotDataset(f"local/{name}", root=plan.path("data", name))
        assert ds.num_episodes >= 2
        recorded = LeRobotDataset(f"local/{name}", root=plan.path("recorded", name))
        assert recorded.num_episodes >= 1
    for variant in ("rt_only", "rt_self", "rt_ext"):
        assert (plan.path("runs", "pencil", variant, "pretrained_model") / "model.safetensors").exists()
    assert (plan.path("runs", "selftouch", "pretrained_model") / "config.json").exists()
    report = plan.path("report.md").read_text(encoding="utf-8")
    assert "Fisher exact" in report and "Case B (RT + Self)" in report and "r summed trace" in report
