"""Leader calibration: GELLO-style offsets, mapping and clipping, JSON round trip, tasa-calibrate on the fake."""

from __future__ import annotations

import io
import json
import logging
import math
import time

import numpy as np
import pytest

from tasa_data.drivers.dynamixel.calibration import LeaderCalibration, LeaderCalibrationError, calibrate
from tasa_data.drivers.dynamixel.cli import main as calibrate_main
from tasa_data.drivers.dynamixel.driver import DynamixelLeader, DynamixelLeaderConfig
from tasa_data.drivers.dynamixel.fake import FakeDynamixelChain
from tasa_data.hand import DEFAULT_PROFILE

P = DEFAULT_PROFILE
N = P.n_joints


@pytest.fixture(autouse=True)
def _drop_cli_log_handler():
    """tasa_data.log binds its handler to the sys.stderr of the first CLI run (a closed capture in later tests)."""
    yield
    root = logging.getLogger()
    for h in [h for h in root.handlers if getattr(h, "_tasa", False)]:
        root.removeHandler(h)


def _assembly(seed: int = 0) -> LeaderCalibration:
    """A leader built with right-angle horn offsets, a few whole turns and some reversed joints."""
    rng = np.random.default_rng(seed)
    return LeaderCalibration(
        id="assembly",
        signs=tuple(rng.choice([-1.0, 1.0], N)),
        offsets=tuple(rng.integers(-6, 7, N) * math.pi / 2),
        scales=(1.0,) * N,
    )


def test_offsets_are_right_angle_multiples_that_recover_the_pose():
    true = _assembly(1)
    pose = P.home_pose
    angles = true.follower_to_angles(pose) + np.random.default_rng(2).uniform(-0.2, 0.2, N)  # placed by hand
    cal = calibrate(angles, pose, signs=np.asarray(true.signs))
    np.testing.assert_allclose(cal.offsets, true.offsets, atol=1e-12)
    assert np.all(
        np.abs(np.asarray(cal.offsets) / (math.pi / 2) - np.rint(np.asarray(cal.offsets) / (math.pi / 2))) < 1e-9
    )
    np.testing.assert_allclose(cal.to_follower(angles), pose + np.asarray(cal.residuals))
    assert max(abs(r) for r in cal.residuals) <= 0.2 + 1e-9
    exact = calibrate(angles, pose, signs=np.asarray(true.signs), offset_step=0.0)
    np.testing.assert_allclose(exact.to_follower(angles), pose, atol=1e-12)


def test_mapping_sign_scale_inverse_and_counts():
    cal = LeaderCalibration(
        id="x", signs=(1.0, -1.0) * (N // 2), offsets=tuple(np.linspace(-3, 3, N)), scales=(1.0, 0.5) * (N // 2)
    )
    q = P.home_pose
    np.testing.assert_allclose(cal.to_follower(cal.follower_to_angles(q)), q)
    counts = cal.follower_to_counts(q)
    assert counts.dtype == np.int64
    np.testing.assert_allclose(cal.to_follower(counts * 2 * math.pi / 4096), q, atol=2 * math.pi / 4096)
    angles = np.zeros(N)
    expected = np.asarray(cal.signs) * np.asarray(cal.scales) * (0 - np.asarray(cal.offsets))
    np.testing.assert_allclose(cal.to_follower(angles), expected)
    with pytest.raises(LeaderCalibrationError, match=f"expected {N}"):
        cal.to_follower(np.zeros(N + 1))


def test_save_load_round_trip_and_bad_files(tmp_path):
    cal = calibrate(np.zeros(N), P.home_pose, servo_ids=tuple(range(1, N + 1)), joint_names=P.joint_names)
    path = cal.save(tmp_path / "sub" / "leader.json")
    loaded = LeaderCalibration.load(path, P)
    assert loaded == cal and len(cal.id) >= 8
    assert calibrate(np.zeros(N), P.home_pose).id != cal.id  # each calibration gets a fresh id
    with pytest.raises(LeaderCalibrationError, match="does not exist: run tasa-calibrate"):
        LeaderCalibration.load(tmp_path / "nope.json")
    (tmp_path / "bad.json").write_text("{not json")
    with pytest.raises(LeaderCalibrationError, match="unreadable"):
        LeaderCalibration.load(tmp_path / "bad.json")
    d = json.loads(path.read_text())
    d["offsets"] = d["offsets"][:-1]
    (tmp_path / "short.json").write_text(json.dumps(d))
    with pytest.raises(LeaderCalibrationError, match="offsets"):
        LeaderCalibration.load(tmp_path / "short.json")
    four = calibrate(np.zeros(2 * N), np.zeros(2 * N), joint_names=tuple(f"j{i}" for i in range(2 * N)))
    with pytest.raises(LeaderCalibrationError, match="re-run tasa-calibrate"):
        four.check_profile(P)


@pytest.fixture
def leader_on_fake(tmp_path):
    made = []

    def _make(chain, cal=None):
        path = None
        if cal is not None:
            path = str(cal.save(tmp_path / "leader.json"))
        cfg = DynamixelLeaderConfig(port="fake-u2d2", baudrate=4_000_000, latency_timer_ms=1.0, calibration_path=path)
        leader = DynamixelLeader(cfg, serial=chain.serial())
        made.append(leader)
        return leader

    yield _make
    for leader in made:
        leader.disconnect()


def test_follower_targets_calibrated_clipped_and_turn_resolved(leader_on_fake):
    true = _assembly(3)
    cal = LeaderCalibration(
        id="c", signs=true.signs, offsets=true.offsets, scales=true.scales, servo_ids=tuple(range(1, N + 1))
    )
    chain = FakeDynamixelChain(range(1, N + 1))
    q = P.home_pose.copy()
    q[0] = P.joint_limits[0, 1] + 0.5  # past the upper limit: must clip
    counts = cal.follower_to_counts(q)
    counts[1] += 4096  # joint 1 powered up a turn away
    chain.set_positions(counts.tolist())
    leader = leader_on_fake(chain)
    leader.connect(start_reader=False)
    assert leader.follower_targets() is None  # no calibration yet
    leader.read_once()
    assert leader.follower_targets() is None
    leader.set_calibration(cal)
    targets, ts = leader.follower_targets()
    assert ts == leader.latest().timestamp_ns
    expected = q.copy()
    expected[0] = P.joint_limits[0, 1]
    np.testing.assert_allclose(targets, expected, atol=2 * math.pi / 4096)
    assert np.all(targets >= P.joint_limits[:, 0]) and np.all(targets <= P.joint_limits[:, 1])


def test_calibration_loaded_by_path_drives_the_simulated_operator_round_trip(leader_on_fake):
    cal = calibrate(np.zeros(N), P.home_pose, servo_ids=tuple(range(1, N + 1)), joint_names=P.joint_names)
    chain = FakeDynamixelChain(range(1, N + 1))
    lo, hi = P.joint_limits.T
    t0 = time.monotonic()
    chain.set_position_source(
        lambda t: cal.follower_to_counts(lo + (hi - lo) * (0.5 + 0.4 * math.sin(t - t0))).tolist()
    )
    leader = leader_on_fake(chain, cal)
    assert leader.calibration.id == cal.id
    leader.connect(start_reader=False)
    for _ in range(5):
        s = leader.read_once()
        want = lo + (hi - lo) * (0.5 + 0.4 * math.sin(s.timestamp_ns * 1e-9 - t0))
        np.testing.assert_allclose(leader.follower_targets()[0], want, atol=0.05)
    wrong = LeaderCalibration(id="w", signs=cal.signs, offsets=cal.offsets, scales=cal.scales, servo_ids=(9,) * N)
    with pytest.raises(LeaderCalibrationError, match="servo IDs"):
        leader.set_calibration(wrong)


def test_tasa_calibrate_on_the_fake_non_interactive(tmp_path, monkeypatch, capsys):
    out = tmp_path / "cal" / "leader.json"
    monkeypatch.setattr("sys.stdin", io.StringIO("\n"))
    rc = calibrate_main(
        [
            "--fake=true",
            f"--output={out}",
            "--verify_s=0.6",
            "--print_hz=10",
            "--leader.latency_timer_ms=1",
            f"--signs={json.dumps([1, -1] * (N // 2))}",
            "--log-level=WARNING",
        ]
    )
    text = capsys.readouterr().out
    assert rc == 0, text
    cal = LeaderCalibration.load(out, P)
    assert f"Saved leader calibration {cal.id}" in text
    assert list(cal.signs) == [1, -1] * (N // 2)
    assert max(abs(r) for r in cal.residuals) < math.radians(15)
    lines = [ln for ln in text.splitlines() if ln.startswith("  ") and ln.split() and _floats(ln)]
    live = [np.asarray(_floats(ln)) for ln in lines if len(_floats(ln)) == N]
    assert len(live) >= 3  # the live follower targets, in degrees, inside the limits
    deg_lo, deg_hi = np.rad2deg(P.joint_limits.T)
    assert all(np.all(v >= deg_lo - 0.1) and np.all(v <= deg_hi + 0.1) for v in live[1:])


def _floats(line: str) -> list[float]:
    try:
        return [float(x) for x in line.split()]
    except ValueError:
        return []


def test_tasa_calibrate_bad_input_is_one_line(monkeypatch, capsys, tmp_path):
    assert calibrate_main(["--leader.ids=[1,1]"]) == 2
    assert calibrate_main(["--fake=true", f"--pose_deg={json.dumps([0.0] * (N - 1))}"]) == 2
    monkeypatch.setattr("sys.stdin", io.StringIO(""))
    assert calibrate_main(["--fake=true", f"--output={tmp_path / 'x.json'}", "--leader.latency_timer_ms=1"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert [ln.startswith("tasa-calibrate: error:") for ln in err if " INFO " not in ln] == [True] * 3
    assert "more than once" in err[0] and "stdin closed" in err[-1]
    assert not (tmp_path / "x.json").exists()
