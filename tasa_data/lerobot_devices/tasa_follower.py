"""The TaSA follower as a LeRobot Robot: the Allegro Hand V4 and its XELA fingertips behind one dict interface.

Wraps the toolkit's drivers (`AllegroHand`, `XelaStream`), real or from the shared simulated rig. The
observation is one float per active joint position (`index_0.pos`, ...) and one per tactile value
(`index_tip_t00_x`, ..., baseline-subtracted counts); the action is one float per active joint target.
Stock `lerobot-record` flattens all of these floats into one `observation.state` (see docs/lerobot.md);
`tasa-record` writes the toolkit's dataset contract instead.
"""

from __future__ import annotations

import logging
import time
from functools import cached_property
from typing import Any

import numpy as np
from lerobot.robots.robot import Robot
from lerobot.utils.decorators import check_if_already_connected, check_if_not_connected

from tasa_data.drivers.errors import DriverError
from tasa_data.hand import HandProfile, get_profile
from tasa_data.lerobot_devices.config_tasa_follower import TasaFollowerConfig
from tasa_data.lerobot_devices.exit_guard import disconnect_at_exit

log = logging.getLogger(__name__)

JOINT_SUFFIX = ".pos"
# The simulated hand streams from a Python thread that a loaded host can pause for tens of ms, which the real
# hand never does; a wider watchdog keeps simulated runs going there (the real default stays 15 ms).
SIM_WATCHDOG_S = 1.0  # as tasa-record gives its fake and simulated hands
# ...and can answer the start-up requests late: wait longer for them than the real hand's 1 s.
SIM_CONNECT_TIMEOUT_S = 5.0


def joint_keys(profile: HandProfile) -> list[str]:
    """LeRobot keys of the active joints, e.g. `index_0.pos`, from the hand profile."""
    return [f"{name}{JOINT_SUFFIX}" for name in profile.joint_names]


class FollowerError(DriverError):
    """The follower cannot give an observation or take an action; the message says what to check."""


class TasaFollower(Robot):
    """Allegro + XELA as a LeRobot robot; `rig=sim` takes the hand and sensors of the shared simulated rig."""

    config_class = TasaFollowerConfig
    name = "tasa_follower"

    def __init__(self, config: TasaFollowerConfig):
        super().__init__(config)
        self.config = config
        self.profile = get_profile(config.profile)
        self.cameras: dict[str, Any] = {}  # lerobot-record sizes its image writers from this
        self.hand: Any = None
        self.xela: Any = None
        self._lease: Any = None
        self._unguard: Any = None
        self._joint_keys = joint_keys(self.profile)
        self._tactile_keys = list(self.profile.tactile_names)
        self._active = list(self.profile.active_joint_indices)

    # ----- features (available before connect) -----
    @cached_property
    def observation_features(self) -> dict[str, type]:
        return {**dict.fromkeys(self._joint_keys, float), **dict.fromkeys(self._tactile_keys, float)}

    @cached_property
    def action_features(self) -> dict[str, type]:
        return dict.fromkeys(self._joint_keys, float)

    # ----- lifecycle -----
    @property
    def is_connected(self) -> bool:
        # True while the devices are held, even after a driver fault, so disconnect() always cleans up.
        return self.hand is not None

    @property
    def is_calibrated(self) -> bool:
        return True  # V4 joints have absolute encoders; the tactile baseline is taken at connect

    @property
    def sim(self) -> Any:
        """The simulated rig in use (rig=sim), else None."""
        return None if self._lease is None else self._lease.sim

    def _build(self) -> None:
        from tasa_data.drivers.allegro.process import make_allegro_hand
        from tasa_data.drivers.xela.driver import XelaStream

        c = self.config
        if c.rig == "sim":
            from tasa_data.lerobot_devices.shared_sim import lease

            self._lease = lease(c.sim, c.profile, role="follower")
            self.xela = XelaStream(self._lease.sim.xela_config(), profile=self.profile)
            hand_cfg = self._lease.sim.allegro_config()
            hand_cfg.watchdog_s = max(hand_cfg.watchdog_s, SIM_WATCHDOG_S)
            hand_cfg.connect_timeout_s = max(hand_cfg.connect_timeout_s, SIM_CONNECT_TIMEOUT_S)
            self.hand = make_allegro_hand(hand_cfg, profile=self.profile)
        else:
            self.xela = XelaStream(c.xela, profile=self.profile)
            self.hand = make_allegro_hand(c.allegro, profile=self.profile)

    @check_if_already_connected
    def connect(self, calibrate: bool = True) -> None:
        """Connect XELA, capture the baseline (fingers free), then start the hand's PD loop."""
        try:
            self._build()
            # After _build: atexit runs last-in first-out, so this device disconnects before its world stops.
            self._unguard = disconnect_at_exit(self)
            self.xela.connect()
            if self.config.capture_baseline:
                self._capture_baseline()
            self.hand.connect()
            self._wait_ready()
        except BaseException:
            self._shutdown()
            raise
        self.configure()
        log.info("%s connected (rig=%s)", self, self.config.rig)

    def _capture_baseline(self) -> None:
        # The simulated operator pauses so that no fingertip touches during the capture (as tasa-record does).
        sim = self.sim
        if sim is not None:
            sim.set_operator_enabled(False)
        try:
            self.xela.capture_baseline(self.config.baseline_s)
        finally:
            if sim is not None:
                sim.set_operator_enabled(True)

    def _wait_ready(self) -> None:
        deadline = time.monotonic() + self.config.ready_timeout_s
        while self.hand.state() is None or self.xela.latest() is None:
            self._check_streams()
            if time.monotonic() > deadline:
                raise FollowerError(
                    f"no hand state or tactile frame within {self.config.ready_timeout_s:g} s after connect: "
                    f"check the Allegro ({self.hand.health()}) and XELA ({self.xela.health()})"
                )
            time.sleep(0.01)

    def calibrate(self) -> None:
        """Nothing to calibrate: the Allegro V4 has absolute joint encoders (this says so and returns)."""
        msg = (
            f"{self}: nothing to calibrate: the Allegro Hand V4 has absolute joint encoders; the XELA baseline is "
            "captured at connect (fingers free). Calibrate the leader with --teleop.type=tasa_leader."
        )
        log.info(msg)
        print(msg)

    def configure(self) -> None:
        """Nothing to configure at run time: gains, caps and rate limits come from --robot.allegro.*."""

    # ----- data -----
    def _check_streams(self) -> None:
        for what, dev in (("Allegro hand", self.hand), ("XELA stream", self.xela)):
            err = dev.error()
            if err is not None:
                raise FollowerError(f"{what} stopped: {err}")

    @check_if_not_connected
    def get_observation(self) -> dict[str, float]:
        """Latest measured active joints (rad) and baseline-subtracted tactile values (counts), by name."""
        self._check_streams()
        state = self.hand.state()
        tactile = self.xela.latest()
        if state is None or tactile is None:
            raise FollowerError("no hand state or tactile frame yet: connect() first and check both devices")
        q = state.q[self._active]
        values = np.asarray(tactile.values, dtype=np.float64).reshape(self.profile.n_tactile)
        obs = dict(zip(self._joint_keys, q.tolist()))
        obs.update(zip(self._tactile_keys, values.tolist()))
        return obs

    @check_if_not_connected
    def send_action(self, action: dict[str, Any]) -> dict[str, float]:
        """Active joint targets (rad) to the PD loop; returns them as clipped to the joint limits."""
        self._check_streams()
        missing = [k for k in self._joint_keys if k not in action]
        if missing:
            raise FollowerError(
                f"action lacks {missing}: the tasa_follower expects {self._joint_keys} (use --teleop.type=tasa_leader "
                "with the same --*.profile)"
            )
        q = np.array([float(action[k]) for k in self._joint_keys], dtype=np.float64)
        self.hand.set_targets(q)  # the driver clips to the limits and rate-limits in the PD loop
        return dict(zip(self._joint_keys, self.profile.clip_to_limits(q).tolist()))

    def disconnect(self) -> None:
        """Torque off (the hand's shut-down sequence), stop XELA, release the simulated rig; idempotent."""
        if self.hand is None:
            return
        self._shutdown()
        log.info("%s disconnected", self)

    def _shutdown(self) -> None:
        hand, xela, lease, unguard = self.hand, self.xela, self._lease, self._unguard
        self.hand = self.xela = self._lease = self._unguard = None
        if unguard is not None:
            unguard()
        try:
            if hand is not None:
                hand.disconnect()  # torque off first, whatever else fails
        finally:
            try:
                if xela is not None:
                    xela.disconnect()
            finally:
                if lease is not None:
                    lease.release()
