"""The quality gate: an episode with too many stale or too old samples is faulted with the figures, or kept with
--keep_degraded and marked so in the sidecar; `tasa-dataset info` shows the sample ages per episode.

The end-to-end tests make the gate trip for sure whatever the machine's load, by declaring the tactile stream's
period 1 us (so its age bound is 3 us, which no sample over a websocket meets)."""

from __future__ import annotations

import pytest

from tasa_data.datasets import sidecar
from tasa_data.datasets.cli import main as dataset_main
from tasa_data.recorders.quality import (
    STEAL_NOTABLE_MS,
    QualityBounds,
    StreamPeriods,
    describe,
    judge_quality,
    rig_periods_ms,
)
from tasa_data.recorders.record_cli import main as record_main
from tasa_data.recorders.rig_config import RigConfig

SUMMARY = {
    "ticks": 100,
    "stale": {"follower": 62, "tactile": 0, "leader": 5},
    "age_ms": {"follower": {"p99": 287.0}, "tactile": {"p99": 9.0}, "leader": {"p99": 14.0}},
}
PERIODS = {"follower": 3.0, "tactile": 10.0, "leader": 5.0, "action": 5.0}


def test_the_verdict_names_each_stream_over_a_bound_with_its_figures():
    q = judge_quality(SUMMARY, PERIODS, QualityBounds())
    assert q["degraded"] and len(q["problems"]) == 1  # leader: 5 % is not over 5 %, 14 ms not over 15 ms
    line = describe(q)
    assert "follower 62.0 % of samples stale (bound 5 %)" in line
    assert "sample age p99 287.0 ms (bound 9.0 ms: 3 x its 3.0 ms period)" in line
    assert q["streams"]["tactile"] == {"stale_pct": 0.0, "age_ms_p99": 9.0, "period_ms": 10.0, "age_bound_ms": 30.0}
    loose = judge_quality(SUMMARY, PERIODS, QualityBounds(max_stale_pct=70, max_age_periods=100))
    assert not loose["degraded"] and describe(loose) == "degraded samples: none"
    # An override of one stream's period; a stream without a known period is judged on its stale share only.
    tight = judge_quality(SUMMARY, {}, QualityBounds(max_stale_pct=70, periods_ms=StreamPeriods(tactile=2.0)))
    assert [p.split()[0] for p in tight["problems"]] == ["tactile"]


# An episode at which every stream went about 100 ms stale at once, with late ticks (a host stall).
STALLED = {
    "ticks": 50,
    "late_ticks": 2,
    "stale": {"follower": 3, "tactile": 2, "leader": 2},
    "age_ms": {"follower": {"p99": 101.0}, "tactile": {"p99": 109.0}, "leader": {"p99": 102.0}},
}


def test_every_stream_over_at_once_with_late_ticks_is_said_to_be_the_host():
    stalled = STALLED
    q = judge_quality(stalled, PERIODS, QualityBounds())
    assert q["degraded"] and q["host_stall"]
    assert "the host held back the recorder's real-time processes" in describe(q) and "not a device" in describe(q)
    # One stream over its bound is that stream's problem, late ticks or not; no late tick: not the host either.
    assert not judge_quality({**SUMMARY, "late_ticks": 3}, PERIODS, QualityBounds())["host_stall"]
    assert not judge_quality({**stalled, "late_ticks": 0}, PERIODS, QualityBounds())["host_stall"]


def test_a_host_stall_with_steal_time_is_said_to_be_the_hypervisor():
    # A VM whose host withheld its vCPUs (steal time over the episode): the message names the hypervisor, with the
    # figure; a little steal (below STEAL_NOTABLE_MS) keeps the in-guest explanation.
    stalled = STALLED
    q = judge_quality({**stalled, "host_steal_ms": 212.0}, PERIODS, QualityBounds())
    assert q["host_stall"] and q["host_steal_ms"] == 212.0
    line = describe(q)
    assert "the hypervisor kept this VM's CPUs off for 212 ms during the episode (steal time)" in line
    assert "not a device" in line and "saturated CPU" not in line
    little = describe(judge_quality({**stalled, "host_steal_ms": STEAL_NOTABLE_MS - 1}, PERIODS, QualityBounds()))
    assert "saturated CPU" in little and "hypervisor" not in little
    # Steal time beside a degraded stream that is not every stream: said as what the host did meanwhile.
    one = describe(judge_quality({**SUMMARY, "host_steal_ms": 300.0}, PERIODS, QualityBounds()))
    assert (
        "follower 62.0 % of samples stale" in one
        and "Meanwhile the hypervisor kept this VM's CPUs off for 300 ms" in one
    )
    assert (
        describe(
            judge_quality(
                {**SUMMARY, "host_steal_ms": 300.0}, PERIODS, QualityBounds(max_stale_pct=70, max_age_periods=100)
            )
        )
        == "degraded samples: none"
    )


def test_steal_time_is_read_from_proc_stat_where_the_kernel_reports_it(tmp_path, monkeypatch):
    from tasa_data.recorders import host_floor

    stat = tmp_path / "stat"
    stat.write_text("cpu  100 0 50 1000 0 0 0 37 0 0\ncpu0 50 0 25 500 0 0 0 20 0 0\n")
    monkeypatch.setattr(host_floor, "_STAT", str(stat))
    assert host_floor.steal_ms() == pytest.approx(37 * 1e3 / host_floor.os.sysconf("SC_CLK_TCK"))
    stat.write_text("cpu  100 0 50 1000\n")  # an old kernel: no steal column
    assert host_floor.steal_ms() is None
    monkeypatch.setattr(host_floor, "_STAT", str(tmp_path / "missing"))
    assert host_floor.steal_ms() is None


def test_a_floor_probe_whose_figures_are_never_read_leaves_no_file_behind(tmp_path, monkeypatch):
    import tempfile

    from tasa_data.recorders.host_floor import HostFloor

    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))
    with HostFloor(period_s=0.002):
        pass  # a test that passes never asks for the figures
    assert list(tmp_path.iterdir()) == []
    with HostFloor(period_s=0.002) as floor:
        pass
    assert floor.result()["period_ms"] == pytest.approx(2.0)  # still readable after the file went
    assert list(tmp_path.iterdir()) == []


def host_floor_steal_reported() -> bool:
    from tasa_data.recorders.host_floor import steal_ms

    return steal_ms() is not None


def test_stream_periods_come_from_the_rig_config():
    cfg = RigConfig()
    cfg.leader.config.read_hz = 250.0
    p = rig_periods_ms(cfg)
    assert p["follower"] == float(cfg.allegro.config.period_ms) and p["tactile"] == 10.0
    assert p["leader"] == p["action"] == 4.0
    with pytest.raises(ValueError, match="max_stale_pct"):
        QualityBounds(max_stale_pct=-1).validate()


def _args(root, *extra: str) -> list[str]:
    return [
        "--rig=fake",
        "--task=self_touch",
        "--episodes=1",
        "--episode_s=0.5",
        "--headless=true",
        "--baseline_s=0.1",
        "--max_faults=1",
        f"--root={root}",
        "--log_level=WARNING",
        # Every stream but tactile judged loosely, so the load of the machine cannot decide the outcome.
        "--quality.max_stale_pct=100",
        "--quality.max_age_periods=3",
        "--quality.periods_ms.follower=1e6",
        "--quality.periods_ms.action=1e6",
        "--quality.periods_ms.leader=1e6",
        "--quality.periods_ms.tactile=0.001",
        *extra,
    ]


@pytest.mark.e2e
def test_a_degraded_episode_is_faulted_with_the_figures_and_not_saved(tmp_path, capsys, host_floor):
    root = tmp_path / "st"
    rc = record_main(_args(root))
    err = capsys.readouterr().err
    if "degraded samples" not in err:  # the fake hand's watchdog on a starved host ended it first
        host_floor.excuse("the episode ended before the quality gate judged it", err)
    assert rc == 2, err[-3000:]
    assert "is not saved: degraded samples: tactile sample age p99" in err
    assert "(bound 0.0 ms: 3 x its 0.0 ms period)" in err and "--keep_degraded true" in err
    assert "stopped after 0/1 episodes: degraded samples: tactile" in err
    assert sidecar.read_episodes(root) == []


@pytest.mark.e2e
def test_keep_degraded_saves_it_marked_and_info_shows_the_ages(tmp_path, capsys, host_floor):
    root = tmp_path / "st"
    rc = record_main(_args(root, "--keep_degraded=true"))
    if rc != 0:
        host_floor.excuse(f"tasa-record exited {rc}", capsys.readouterr().err)
    assert rc == 0
    (rec,) = sidecar.read_episodes(root)
    q = rec.sync["quality"]
    assert q["degraded"] and q["problems"][0].startswith("tactile sample age p99")
    assert q["streams"]["tactile"]["age_bound_ms"] == 0.003 and q["streams"]["tactile"]["age_ms_p99"] > 0.003
    if host_floor_steal_reported():  # the episode's steal time is kept beside the verdict (Linux with a steal column)
        assert rec.sync["host_steal_ms"] >= 0.0 and q["host_steal_ms"] == rec.sync["host_steal_ms"]
    assert rec.extra["degraded"].startswith("degraded samples: tactile")
    assert "kept, marked degraded" in capsys.readouterr().err
    assert dataset_main(["info", f"--root={root}"]) == 0
    out = capsys.readouterr().out
    assert "sample age p99 per recorded episode (ms; stale share in brackets):" in out
    line = next(ln for ln in out.splitlines() if ln.strip().startswith("episode    0:"))
    assert "tactile" in line and "follower" in line and line.endswith("DEGRADED")
    assert "1 degraded episodes kept" in out


def test_info_lists_the_sample_ages_of_each_recorded_episode(tmp_path):
    from dataclasses import replace

    from dataset_factory import Spec, make_dataset

    from tasa_data.datasets.info import dataset_info, format_info

    root = tmp_path / "st"
    make_dataset(root, "self_touch", [Spec(source_id=1), Spec(source_id=2), Spec(source_id=3)])
    recs = sidecar.read_episodes(root)
    sync = {**SUMMARY, "quality": judge_quality(SUMMARY, PERIODS, QualityBounds())}
    recs[0] = replace(recs[0], sync={**sync, "quality": {"degraded": False}})
    recs[1] = replace(recs[1], sync=sync, extra={**recs[1].extra, "degraded": describe(sync["quality"])})
    sidecar.write_episodes(root, recs)  # episode 2 keeps no sample ages (as a generated one)
    d = dataset_info(root)
    assert d["degraded_kept"] == 1 and [e["degraded"] for e in d["episode_ages"]] == [False, True, False]
    text = format_info(d)
    lines = [ln.strip() for ln in text.splitlines() if ln.strip().startswith("episode ")]
    assert lines == [
        "episode    0: follower 287.0 (62 %) leader 14.0 (5 %) tactile 9.0 (0 %)",
        "episode    1: follower 287.0 (62 %) leader 14.0 (5 %) tactile 9.0 (0 %)  DEGRADED",
    ]
    assert "1 degraded episodes kept" in text


def test_a_stale_stream_on_a_simulated_rig_is_said_to_be_the_simulation_falling_behind():
    from tasa_data.recorders.session import fault_advice

    stale = "follower stream stale for 0.55 s (last sample 600 ms old, bound 50 ms)"
    for kind in ("sim", "fake"):
        advice = fault_advice(stale, kind)
        assert "simulated device fell behind" in advice and "load average" in advice and "no cable" in advice
    assert "check the device" in fault_advice(stale, "real")
    # A device's own failure on a simulated rig is not blamed on the host.
    assert "check the device" in fault_advice("follower stream failed: the sim-world process died", "sim")
