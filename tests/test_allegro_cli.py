"""`tasa-allegro` against a simulated hand: info, home, watch, off, and one-line errors."""

import itertools
import os

import pytest

from tasa_data.drivers.allegro.cli import main

_ids = itertools.count()


@pytest.fixture
def sim_args():
    channel = f"test-allegro-cli-{os.getpid()}-{next(_ids)}"
    return ["--interface=virtual", f"--channel={channel}", "--simulate=true", "--watchdog_s=0.5"]


def test_info_prints_the_hand(sim_args, capsys):
    assert main(["info", *sim_args, "--run_s=0.1", "--connect_timeout_s=5"]) == 0
    out = capsys.readouterr().out
    assert "SAH040S0" in out and "hw_version" in out and "joints (deg)" in out and "Hz" in out


def test_home_reaches_the_home_pose(sim_args, capsys):
    assert main(["home", *sim_args, "--speed_rad_s=3", "--hold_s=0", "--connect_timeout_s=5"]) == 0
    assert "home reached" in capsys.readouterr().out


def test_watch_prints_joints(sim_args, capsys):
    assert main(["watch", *sim_args, "--duration_s=0.2", "--print_hz=20", "--connect_timeout_s=5"]) == 0
    out = capsys.readouterr().out
    assert "q   index" in out and "pwm index" in out


def test_off_sends_the_shutdown(sim_args, capsys):
    assert main(["off", *sim_args]) == 0
    assert "SYSTEM_OFF" in capsys.readouterr().out


def test_no_hand_is_a_one_line_error(capsys):
    rc = main(
        ["info", "--interface=virtual", f"--channel=test-allegro-cli-none-{os.getpid()}", "--connect_timeout_s=0.1"]
    )
    assert rc == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "no HAND_INFO reply" in err[0]


def test_simulate_needs_the_virtual_interface(capsys):
    assert main(["info", "--interface=socketcan", "--simulate=true"]) == 2
    assert "--interface=virtual" in capsys.readouterr().err
