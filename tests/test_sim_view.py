"""`tasa-sim view`: a clear refusal without a display, and the stepping loop the window would show."""

import numpy as np
import pytest

from tasa_data.sim import cli
from tasa_data.sim.generate import expert_driver
from tasa_data.sim.viewer import display_problem, run_view
from tasa_data.sim.world import World


class CountingViewer:
    """Stands in for MuJoCo's passive viewer: counts syncs, closes itself after `open_for` of them."""

    def __init__(self, world: World, open_for: int = 10**9) -> None:
        self.world, self.open_for, self.syncs, self.times = world, open_for, 0, []

    def is_running(self) -> bool:
        return self.syncs < self.open_for

    def sync(self) -> None:
        self.syncs += 1
        self.times.append(self.world.t)

    def close(self) -> None:
        pass


def test_no_display_is_refused_with_what_to_check(monkeypatch, capsys):
    assert "DISPLAY" in display_problem({}, "linux")
    assert display_problem({"DISPLAY": ":0"}, "linux") == ""
    assert display_problem({}, "darwin") == ""  # macOS needs no DISPLAY (mjpython is checked at launch)
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    monkeypatch.setattr("sys.platform", "linux")
    assert cli.main(["view", "--task=pencil"]) == 2
    err = capsys.readouterr().err
    assert "DISPLAY" in err and "tasa-sim preview" in err


def test_bad_condition_is_refused_before_any_window(capsys):
    assert cli.main(["view", "--task=coin", "--condition.coin=2yen", "--condition.slot=left"]) == 2
    assert "1yen" in capsys.readouterr().err


def test_view_loop_steps_the_world_once_per_command_period_and_stops_when_closed():
    world = World(1, task="pencil", conditions=[{"diameter": 0.7, "angle": -20}], seeds=[3])
    q0 = world.q.copy()
    viewer = CountingViewer(world)
    shown = run_view(world, expert_driver(world, dart=False), 0.5, viewer, speed=0)
    period = 1.0 / world.preset.command_hz
    assert shown == viewer.syncs == round(0.5 * world.preset.command_hz)
    np.testing.assert_allclose(np.diff(viewer.times), period, rtol=1e-6)
    assert not np.allclose(world.q, q0)  # the expert moved the hand

    closed = CountingViewer(world, open_for=7)
    assert run_view(world, expert_driver(world, dart=False), 0.5, closed, speed=0) == 7


def test_view_paces_to_the_wall_clock():
    world = World(1, task="self_touch", seeds=[0])
    now = [0.0]
    slept: list[float] = []

    def sleep(s: float) -> None:
        slept.append(s)
        now[0] += s

    command = lambda w, t: (w.q_cmd, None)  # noqa: E731 - hold still
    run_view(world, command, 0.2, CountingViewer(world), speed=0.5, clock=lambda: now[0], sleep=sleep)
    # 0.2 s simulated at half speed: 0.4 s of wall clock, slept in command periods.
    assert now[0] == pytest.approx(0.4, abs=1e-9)
    assert len(slept) == round(0.2 * world.preset.command_hz)
