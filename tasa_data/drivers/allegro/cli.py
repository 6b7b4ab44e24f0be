"""`tasa-allegro`: check an Allegro Hand V4 at the rig: print its info, watch its joints, move home slowly, turn off.

tasa-allegro info  --interface=socketcan --channel=can0
tasa-allegro watch --duration_s=10            (holds the pose it finds; --hold=false leaves it limp)
tasa-allegro home  --speed_rad_s=0.3
tasa-allegro off                              (SET_PERIOD 0, SYSTEM_OFF; no start-up)
tasa-allegro info  --interface=virtual --channel=demo --simulate=true   (a simulated hand, no hardware)
"""

from __future__ import annotations

import contextlib
import time
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

from tasa_data.cli import CliError, Subcommand, run_subcommands
from tasa_data.drivers.allegro.driver import AllegroConfig, AllegroError, AllegroHand, send_off
from tasa_data.drivers.allegro.process import make_allegro_hand
from tasa_data.hand import ALLEGRO_FINGERS, JOINTS_PER_FINGER, HandProfile

SIMULATED_WATCHDOG_S = 0.25


@dataclass
class AllegroCliConfig:
    """Where the hand is and how to drive it."""

    # python-can interface: socketcan, pcan, or virtual (with --simulate=true).
    interface: str = "socketcan"
    # CAN channel: can0 (socketcan), PCAN_USBBUS1 (pcan), any name (virtual).
    channel: str = "can0"
    # Bitrate in bit/s for interfaces that set it (pcan); socketcan takes it from `ip link`.
    bitrate: int = 1_000_000
    # Allegro device id (0 unless reconfigured).
    device_id: int = 0
    # The hand's side: left (the TaSA rig) or right.
    handedness: str = "left"
    # Start a simulated hand on the virtual channel (needs --interface=virtual).
    simulate: bool = False
    # PD gains (PWM counts per rad, per rad/s), all joints.
    kp: float = 600.0
    kd: float = 15.0
    # Watchdog: torque off when position frames stop this long (s).
    watchdog_s: float = 0.015
    # Seconds to wait for each start-up reply.
    connect_timeout_s: float = 1.0
    log_level: str = "INFO"


@dataclass
class InfoConfig(AllegroCliConfig):
    """Connect, print hardware info and loop health after a short run, disconnect."""

    # Seconds of PD loop (holding the current pose) before the health figures are printed.
    run_s: float = 0.5


@dataclass
class WatchConfig(AllegroCliConfig):
    """Print joints (degrees) and PWM live."""

    # Seconds to watch; 0 watches until Ctrl-C.
    duration_s: float = 0.0
    # Lines printed per second.
    print_hz: float = 5.0
    # Hold the pose found at connect (PD on); false sets the gains to zero (the hand goes limp).
    hold: bool = True


@dataclass
class HomeConfig(AllegroCliConfig):
    """Move slowly to the home pose and report the remaining error."""

    # Joint speed of the move (rad/s).
    speed_rad_s: float = 0.3
    # Done when every joint is this close to home (rad).
    tolerance_rad: float = 0.05
    # Give up after this long (s).
    timeout_s: float = 20.0
    # Keep holding home this long before turning off (s).
    hold_s: float = 0.5


@dataclass
class OffConfig(AllegroCliConfig):
    """Send SET_PERIOD 0 and SYSTEM_OFF without the start-up sequence (a hand left on by a crash)."""


def _driver_config(cfg: AllegroCliConfig) -> AllegroConfig:
    return AllegroConfig(
        interface=cfg.interface,
        channel=cfg.channel,
        bitrate=cfg.bitrate,
        device_id=cfg.device_id,
        handedness=cfg.handedness,
        kp=cfg.kp,
        kd=cfg.kd,
        # The simulated hand is a Python thread on this host: a loaded machine can pause it for tens of ms,
        # which a real hand never does, so --simulate widens the watchdog (as the fake and sim rigs do).
        watchdog_s=max(cfg.watchdog_s, SIMULATED_WATCHDOG_S) if cfg.simulate else cfg.watchdog_s,
        connect_timeout_s=cfg.connect_timeout_s,
    )


@contextlib.contextmanager
def _simulated(cfg: AllegroCliConfig) -> Iterator[None]:
    if not cfg.simulate:
        yield
        return
    if cfg.interface != "virtual":
        raise CliError(f"--simulate=true needs --interface=virtual (got {cfg.interface!r})")
    from tasa_data.drivers.allegro.fake import SimulatedAllegro

    # Start away from home (all joints at 0, clipped to the limits) so `home` has something to do.
    profile = _profile(cfg)
    start = profile.clip_to_limits(np.zeros(len(profile.all_joint_names)))
    with SimulatedAllegro(cfg.channel, handedness=cfg.handedness, device_id=cfg.device_id, initial_q=start):
        yield


def _profile(cfg: AllegroCliConfig) -> HandProfile:
    if cfg.handedness == "left":
        return HandProfile(handedness="left")
    if cfg.handedness == "right":
        return HandProfile(handedness="right")
    raise CliError(f"--handedness must be left or right, got {cfg.handedness!r}")


@contextlib.contextmanager
def _hand(cfg: AllegroCliConfig) -> Iterator[AllegroHand]:
    profile = _profile(cfg)
    try:
        with _simulated(cfg), make_allegro_hand(_driver_config(cfg), profile=profile) as hand:
            yield hand
            err = hand.error()
            if err is not None:
                raise err
    except AllegroError as e:
        raise CliError(str(e)) from None


def _deg_line(values: npt.NDArray[np.float64]) -> str:
    groups = []
    for f, finger in enumerate(ALLEGRO_FINGERS):
        part = values[f * JOINTS_PER_FINGER : (f + 1) * JOINTS_PER_FINGER]
        groups.append(f"{finger[:5]:>5} " + " ".join(f"{v:6.1f}" for v in part))
    return " | ".join(groups)


def _health_line(h: dict[str, Any]) -> str:
    def us(v: float | None) -> str:
        return "-" if v is None else f"{v:.0f}"

    return (
        f"{h['rate_hz']:.0f} Hz, latency p50/p99/max {us(h['latency_us_p50'])}/{us(h['latency_us_p99'])}/"
        f"{us(h['latency_us_max'])} us, incomplete {h['incomplete_cycles']}, dropped {h['dropped_cycles']}, "
        f"malformed {h['malformed_frames']}, unknown {h['unknown_frames']}, error frames {h['error_frames']}"
    )


def cmd_info(cfg: InfoConfig) -> int:
    with _hand(cfg) as hand:
        hand.request_info()  # a fresh HAND_INFO: temperature and status with the servos on
        time.sleep(max(0.0, cfg.run_s))
        for key, value in hand.info().items():
            print(f"{key:<18} {value}")
        state = hand.state()
        if state is not None:
            print(f"{'joints (deg)':<18} {_deg_line(np.rad2deg(state.q))}")
        print(f"{'loop':<18} {_health_line(hand.health())}")
    return 0


def cmd_watch(cfg: WatchConfig) -> int:
    with _hand(cfg) as hand:
        if not cfg.hold:
            hand.set_gains(kp=0.0, kd=0.0)
        print("joints in degrees, then PWM; Ctrl-C stops (the hand is turned off on the way out)")
        t0 = time.monotonic()
        period = 1.0 / max(cfg.print_hz, 0.1)
        while cfg.duration_s <= 0 or time.monotonic() - t0 < cfg.duration_s:
            state = hand.state()
            if hand.error() is not None:
                break
            if state is not None:
                print(f"q   {_deg_line(np.rad2deg(state.q))}")
                print(f"pwm {_deg_line(state.pwm)}")
            time.sleep(period)
        print(f"loop: {_health_line(hand.health())}")
    return 0


def cmd_home(cfg: HomeConfig) -> int:
    if not cfg.speed_rad_s > 0:
        raise CliError(f"--speed_rad_s must be > 0, got {cfg.speed_rad_s}")
    with _hand(cfg) as hand:
        home = hand.profile.home_pose_all
        state = hand.state()
        assert state is not None  # connect returns after the first cycle
        start = hand.profile.clip_to_limits(state.q)
        distance = float(np.max(np.abs(home - start)))
        move_s = distance / cfg.speed_rad_s
        print(f"moving home: largest joint travel {np.rad2deg(distance):.1f} deg over {move_s:.1f} s")
        t0 = time.monotonic()
        while True:
            t = time.monotonic() - t0
            alpha = 1.0 if move_s <= 0 else min(1.0, t / move_s)
            hand.set_targets(start + alpha * (home - start))
            state = hand.state()
            err = float(np.max(np.abs(state.q - home))) if state is not None else float("inf")
            if alpha >= 1.0 and err < cfg.tolerance_rad:
                break
            if hand.error() is not None:
                break
            if t > move_s + cfg.timeout_s:
                raise CliError(
                    f"hand did not reach home within {cfg.tolerance_rad} rad ({np.rad2deg(err):.1f} deg off after "
                    f"{t:.0f} s): check for an obstruction, the gains (--kp/--kd) and the joint calibration"
                )
            time.sleep(0.01)
        time.sleep(max(0.0, cfg.hold_s))
        state = hand.state()
        assert state is not None
        print(f"home reached: largest error {np.rad2deg(np.max(np.abs(state.q - home))):.2f} deg")
        print(f"q (deg) {_deg_line(np.rad2deg(state.q))}")
    return 0


def cmd_off(cfg: OffConfig) -> int:
    import can

    with _simulated(cfg):
        try:
            bus = can.Bus(interface=cfg.interface, channel=cfg.channel, bitrate=cfg.bitrate)
        except (can.CanError, OSError, ValueError, ImportError) as e:
            raise CliError(f"cannot open CAN {cfg.interface} channel {cfg.channel!r}: {e}") from None
        try:
            send_off(bus, cfg.device_id)
        finally:
            bus.shutdown()
    print(f"sent SET_PERIOD 0 and SYSTEM_OFF to device {cfg.device_id} on {cfg.interface} {cfg.channel}")
    return 0


COMMANDS: dict[str, Subcommand] = {
    "info": (InfoConfig, cmd_info, "connect, print hardware info, joints and loop health"),
    "watch": (WatchConfig, cmd_watch, "print joints (deg) and PWM live"),
    "home": (HomeConfig, cmd_home, "move slowly to the home pose"),
    "off": (OffConfig, cmd_off, "stop the stream and turn the servos off"),
}


def main(argv: list[str] | None = None) -> int:
    return run_subcommands(COMMANDS, "tasa-allegro", argv)


if __name__ == "__main__":
    raise SystemExit(main())
