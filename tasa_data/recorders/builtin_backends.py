"""The built-in backends: how `real`, `fake` and `sim` build the driver of each device.

`real` builds the driver from its config (ports, channel, URL); `fake` starts the driver's wire-level
fake on loopback and connects the real driver to it; `sim` takes the driver configs and seams from the
simulated world (`tasa_data.sim.SimRig`). The camera is lerobot's OpenCV camera for `real` and a
deterministic fake for `fake` and `sim`. `BUILTIN_BACKENDS` is the table the registry starts from.
"""

from __future__ import annotations

import itertools
import math
import os
from collections.abc import Callable

import numpy as np

from tasa_data.drivers.allegro.driver import AllegroConfig
from tasa_data.drivers.dynamixel.driver import DynamixelLeaderConfig
from tasa_data.drivers.xela.driver import XelaConfig
from tasa_data.hand import HandProfile
from tasa_data.recorders.camera import CameraConfig
from tasa_data.recorders.rig_context import Factory, RigContext, RigError


# ----- real -----
def _leader_real(ctx: RigContext, cfg: DynamixelLeaderConfig):
    from tasa_data.drivers.dynamixel.driver import DynamixelLeader

    if not cfg.calibration_path:
        raise RigError(
            "the leader has no calibration: set devices.leader.config.calibration_path to the JSON from tasa-calibrate"
        )
    return DynamixelLeader(cfg, profile=ctx.profile)


def _allegro_real(ctx: RigContext, cfg: AllegroConfig):
    from tasa_data.drivers.allegro.process import make_allegro_hand

    return make_allegro_hand(cfg, profile=ctx.profile)  # the PD loop in its own process (pd_isolation)


def _xela_real(ctx: RigContext, cfg: XelaConfig):
    from tasa_data.drivers.xela.driver import XelaStream

    return XelaStream(cfg, profile=ctx.profile)


# ----- fake: the wire-level fakes on loopback, with a scripted operator on the leader -----
_channel_ids = itertools.count()
# The fake and simulated hands' PD watchdog in tasa-record: their 333 Hz streams are Python threads on a shared,
# possibly busy host, so they get 1 s where a real hand gets 15 ms (0.25 s stalls happen on a loaded 2-core machine).
# A larger --devices.allegro.config.watchdog_s widens it further.
FAKE_ALLEGRO_WATCHDOG_S = 1.0


def fake_leader_calibration(profile: HandProfile, ids: tuple[int, ...]):
    """An identity leader calibration (leader angle = follower angle), for fake rigs."""
    from tasa_data.drivers.dynamixel.calibration import LeaderCalibration

    n = profile.n_joints
    return LeaderCalibration(
        id="fake-identity",
        signs=(1.0,) * n,
        offsets=(0.0,) * n,
        scales=(1.0,) * n,
        servo_ids=tuple(ids),
        joint_names=tuple(profile.joint_names),
    )


def scripted_operator(profile: HandProfile, seed: int = 0, amplitude: float = 0.25) -> Callable[[float], np.ndarray]:
    """Follower joint angles over time for a fake operator: slow sinusoids around the middle of each range."""
    rng = np.random.default_rng(seed)
    lo, hi = profile.joint_limits[:, 0], profile.joint_limits[:, 1]
    centre = (lo + hi) / 2
    freq = rng.uniform(0.1, 0.4, size=profile.n_joints)
    phase = rng.uniform(0, 2 * math.pi, size=profile.n_joints)
    amp = np.minimum(amplitude, (hi - lo) / 2 * 0.8)

    def q(t: float) -> np.ndarray:
        return centre + amp * np.sin(2 * math.pi * freq * t + phase)

    return q


def _leader_fake(ctx: RigContext, cfg: DynamixelLeaderConfig):
    from tasa_data.drivers.dynamixel.driver import DynamixelLeader
    from tasa_data.drivers.dynamixel.fake import FakeDynamixelChain

    ids = cfg.resolved_ids(ctx.profile)
    chain = FakeDynamixelChain(ids, seed=ctx.seed)
    cal = fake_leader_calibration(ctx.profile, ids)
    motion = scripted_operator(ctx.profile, ctx.seed)
    chain.set_position_source(lambda t: [int(c) for c in cal.follower_to_counts(motion(t))])
    ctx.fakes["leader"] = chain
    leader = DynamixelLeader(cfg, serial=chain.serial(), profile=ctx.profile)
    leader.set_calibration(cal)
    return leader


def _allegro_fake(ctx: RigContext, cfg: AllegroConfig):
    import tempfile

    from tasa_data.drivers.allegro.can_link import INTERFACE, CanLinkBus
    from tasa_data.drivers.allegro.fake import SimulatedAllegro
    from tasa_data.drivers.allegro.process import make_allegro_hand

    channel = f"tasa-fake-{os.getpid()}-{next(_channel_ids)}"
    # The simulated hand listens on a CAN link (a socket), so the driver's PD loop runs in its own process as
    # with a real adapter.
    link_dir = tempfile.mkdtemp(prefix="tasa-fake-can-")
    hand_socket = os.path.join(link_dir, "hand.sock")
    link = CanLinkBus(hand_socket)
    fake = SimulatedAllegro(channel, handedness=ctx.profile.handedness, profile=ctx.profile, bus=link)
    fake.start()
    ctx.fakes["allegro"] = fake
    ctx.cleanup.append(lambda: os.rmdir(link_dir) if os.path.isdir(link_dir) else None)
    ctx.cleanup.append(link.shutdown)
    ctx.cleanup.append(fake.stop)
    cfg.interface, cfg.channel, cfg.bus_kwargs = INTERFACE, channel, {"peer": hand_socket}
    # The fake's 333 Hz stream is a Python thread: on a loaded machine it can pause for tens of ms, which the
    # real hand never does. A wider watchdog keeps fake rigs usable there; the real default stays 15 ms.
    cfg.watchdog_s = max(cfg.watchdog_s, FAKE_ALLEGRO_WATCHDOG_S)
    return make_allegro_hand(cfg, profile=ctx.profile)


def _xela_fake(ctx: RigContext, cfg: XelaConfig):
    from tasa_data.drivers.xela.driver import XelaStream
    from tasa_data.drivers.xela.fake import FakeXelaServer

    server = FakeXelaServer(layout="per_tip", rate_hz=100.0, profile=ctx.profile, seed=ctx.seed)
    server.start()
    ctx.fakes["xela"] = server
    ctx.cleanup.append(server.stop)
    cfg.url, cfg.fingertip_map = server.url, "per_tip"
    return XelaStream(cfg, profile=ctx.profile)


# ----- sim: the simulated world hands out the driver configs and seams -----
def _leader_sim(ctx: RigContext, cfg: DynamixelLeaderConfig):
    from tasa_data.drivers.dynamixel.driver import DynamixelLeader

    sim = ctx.get_sim()
    leader = DynamixelLeader(sim.leader_config(), serial=sim.leader_serial(), profile=ctx.profile)
    cal = getattr(sim, "leader_calibration", None)
    if leader.calibration is None and cal is not None:
        leader.set_calibration(cal() if callable(cal) else cal)
    return leader


def _allegro_sim(ctx: RigContext, cfg: AllegroConfig):
    from tasa_data.drivers.allegro.process import make_allegro_hand

    sim_cfg = ctx.get_sim().allegro_config()
    # The simulated hand is a Python thread too: 1 s, or wider where the rig config asks for it.
    sim_cfg.watchdog_s = max(cfg.watchdog_s, sim_cfg.watchdog_s, FAKE_ALLEGRO_WATCHDOG_S)
    return make_allegro_hand(sim_cfg, profile=ctx.profile)


def _xela_sim(ctx: RigContext, cfg: XelaConfig):
    from tasa_data.drivers.xela.driver import XelaStream

    return XelaStream(ctx.get_sim().xela_config(), profile=ctx.profile)


# ----- camera: lerobot's OpenCV camera, or the deterministic fake for both fake and sim rigs -----
def _camera_real(ctx: RigContext, cfg: CameraConfig):
    from tasa_data.recorders.camera import OpenCVCameraAdapter

    return OpenCVCameraAdapter(cfg)


def _camera_fake(ctx: RigContext, cfg: CameraConfig):
    from tasa_data.recorders.camera import FakeCamera

    camera = FakeCamera(cfg)
    ctx.fakes["camera"] = camera
    return camera


BUILTIN_BACKENDS: dict[str, dict[str, Factory]] = {
    "leader": {"real": _leader_real, "fake": _leader_fake, "sim": _leader_sim},
    "allegro": {"real": _allegro_real, "fake": _allegro_fake, "sim": _allegro_sim},
    "xela": {"real": _xela_real, "fake": _xela_fake, "sim": _xela_sim},
    "camera": {"real": _camera_real, "fake": _camera_fake, "sim": _camera_fake},
}
