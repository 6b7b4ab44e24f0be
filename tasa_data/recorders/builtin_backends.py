"""The built-in backends: how `real`, `fake` and `sim` build the driver of each device.

`real` builds the driver from its config (ports, channel, URL); `fake` starts the driver's wire-level
fake on loopback and connects the real driver to it; `sim` takes the driver configs and seams from the
simulated world (`tasa_data.sim.SimRig`). The camera is lerobot's OpenCV camera for `real` and a
deterministic fake for `fake` and `sim`. `BUILTIN_BACKENDS` is the table the registry starts from.
"""

from __future__ import annotations

import contextlib
import itertools
import os
import time
from typing import Any

from tasa_data.drivers.allegro.driver import AllegroConfig
from tasa_data.drivers.dynamixel.driver import DynamixelLeaderConfig
from tasa_data.drivers.xela.driver import XelaConfig
from tasa_data.recorders.camera import CameraConfig
from tasa_data.recorders.fake_devices import fake_leader_calibration, scripted_operator
from tasa_data.recorders.rig_context import Factory, RigContext, RigError

__all__ = ["BUILTIN_BACKENDS", "FAKE_ALLEGRO_WATCHDOG_S", "fake_leader_calibration", "scripted_operator"]

_FAKES = "tasa_data.recorders.fake_devices"


def _readers_apart(ctx: RigContext) -> bool:
    """Whether the leader, XELA and camera readers run in processes of their own (RigConfig.reader_isolation)."""
    return ctx.reader_isolation == "process"


# ----- real -----
def _leader_real(ctx: RigContext, cfg: DynamixelLeaderConfig):
    from tasa_data.drivers.dynamixel.driver import DynamixelLeader

    if not cfg.calibration_path:
        raise RigError(
            "the leader has no calibration: set devices.leader.config.calibration_path to the JSON from tasa-calibrate"
        )
    if _readers_apart(ctx):
        from tasa_data.drivers.dynamixel.process import DynamixelLeaderProcess

        return DynamixelLeaderProcess(cfg, profile=ctx.profile)  # the sync-read loop opens the port in its process
    return DynamixelLeader(cfg, profile=ctx.profile)


def _allegro_real(ctx: RigContext, cfg: AllegroConfig):
    from tasa_data.drivers.allegro.process import make_allegro_hand

    return make_allegro_hand(cfg, profile=ctx.profile)  # the PD loop in its own process (pd_isolation)


def _xela_real(ctx: RigContext, cfg: XelaConfig):
    from tasa_data.drivers.xela.driver import XelaStream

    if _readers_apart(ctx):
        from tasa_data.drivers.xela.process import XelaStreamProcess

        return XelaStreamProcess(cfg, profile=ctx.profile)  # the websocket client in its own process
    return XelaStream(cfg, profile=ctx.profile)


# ----- fake: the wire-level fakes on loopback, with a scripted operator on the leader -----
_channel_ids = itertools.count()
# The fake and simulated hands' PD watchdog in tasa-record: their 333 Hz streams are Python threads on a shared,
# possibly busy host, so they get 1 s where a real hand gets 15 ms (0.25 s stalls happen on a loaded 2-core machine).
# A larger --devices.allegro.config.watchdog_s widens it further.
FAKE_ALLEGRO_WATCHDOG_S = 1.0


def _leader_fake(ctx: RigContext, cfg: DynamixelLeaderConfig):
    from tasa_data.drivers.dynamixel.driver import DynamixelLeader
    from tasa_data.drivers.dynamixel.fake import FakeDynamixelChain

    ids = cfg.resolved_ids(ctx.profile)
    cal = fake_leader_calibration(ctx.profile, ids)
    if cfg.baudrate == DynamixelLeaderConfig.baudrate:
        # A U2D2 leader runs at 1 Mbaud or more (docs/hardware.md); at the factory 57600 the fake chain's wire time
        # alone holds eight servos to about 40 reads a second. The simulated rig's leader runs at 1 Mbaud too.
        cfg.baudrate = 1_000_000
    if _readers_apart(ctx):
        from tasa_data.drivers.dynamixel.process import DynamixelLeaderProcess

        # The chain and its scripted operator run in the leader's reader process, beside the reader.
        spec = (f"{_FAKES}:scripted_leader_chain", {"ids": ids, "seed": ctx.seed, "profile": ctx.profile})
        remote = DynamixelLeaderProcess(cfg, profile=ctx.profile, serial_factory=spec)
        remote.set_calibration(cal)
        ctx.fakes["leader"] = remote.remote_fake()
        return remote
    chain = FakeDynamixelChain(ids, seed=ctx.seed)
    motion = scripted_operator(ctx.profile, ctx.seed)
    chain.set_position_source(lambda t: [int(c) for c in cal.follower_to_counts(motion(t))])
    ctx.fakes["leader"] = chain
    leader = DynamixelLeader(cfg, serial=chain.serial(), profile=ctx.profile)
    leader.set_calibration(cal)
    return leader


def _allegro_fake(ctx: RigContext, cfg: AllegroConfig):
    import shutil
    import tempfile

    from tasa_data.drivers.allegro.can_link import INTERFACE, CanLinkBus
    from tasa_data.drivers.allegro.fake import SimulatedAllegro
    from tasa_data.drivers.allegro.process import make_allegro_hand

    channel = f"tasa-fake-{os.getpid()}-{next(_channel_ids)}"
    # The simulated hand listens on a CAN link (a socket), so the driver's PD loop runs in its own process as
    # with a real adapter.
    link_dir = tempfile.mkdtemp(prefix="tasa-fake-can-")
    hand_socket = os.path.join(link_dir, "hand.sock")
    ctx.cleanup.append(lambda: shutil.rmtree(link_dir, ignore_errors=True))  # with a socket a killed peer left
    if _readers_apart(ctx):
        from tasa_data.drivers.allegro.protocol import AllegroError
        from tasa_data.drivers.reader_process import SIM_DEVICE_PRIORITY, ReaderProcess, RemoteFake

        # The simulated hand in a process of its own (the fake rig then shares no GIL with the recorder at all),
        # below the readers' priority as hardware stand-ins are.
        host = ReaderProcess(
            "fake-allegro", f"{_FAKES}:SimulatedHandHost", [], f"simulated Allegro hand on {hand_socket}",
            AllegroError, SIM_DEVICE_PRIORITY,
        )  # fmt: skip
        kwargs = {"channel": channel, "handedness": ctx.profile.handedness, "profile": ctx.profile}
        host.start((hand_socket, kwargs))
        ctx.cleanup.append(host.stop)
        ctx.fakes["allegro"] = RemoteFake(host, "simulated Allegro hand")
    else:
        link = CanLinkBus(hand_socket)
        fake = SimulatedAllegro(channel, handedness=ctx.profile.handedness, profile=ctx.profile, bus=link)
        fake.start()
        ctx.fakes["allegro"] = fake
        ctx.cleanup.append(link.shutdown)
        ctx.cleanup.append(fake.stop)
    cfg.interface, cfg.channel, cfg.bus_kwargs = INTERFACE, channel, {"peer": hand_socket}
    # The fake's 333 Hz stream is a Python thread (in its own process with reader_isolation "process"): on a loaded
    # machine it can pause for tens of ms, which the real hand never does. A wider watchdog keeps fake rigs usable
    # there; the real default stays 15 ms.
    cfg.watchdog_s = max(cfg.watchdog_s, FAKE_ALLEGRO_WATCHDOG_S)
    cfg.simulated = True  # a watchdog trip says the fake hand fell behind, not that a cable is loose
    return make_allegro_hand(cfg, profile=ctx.profile)


def _xela_fake(ctx: RigContext, cfg: XelaConfig):
    from tasa_data.drivers.xela.driver import XelaStream
    from tasa_data.drivers.xela.fake import FakeXelaServer

    if _readers_apart(ctx):
        from tasa_data.drivers.xela.process import XelaStreamProcess

        # The fake server runs in the XELA reader's process, beside the client.
        kwargs = {"layout": "per_tip", "rate_hz": 100.0, "profile": ctx.profile, "seed": ctx.seed}
        cfg.fingertip_map = "per_tip"
        remote = XelaStreamProcess(
            cfg, profile=ctx.profile, fake=("tasa_data.drivers.xela.fake:FakeXelaServer", kwargs)
        )
        ctx.fakes["xela"] = remote.remote_fake()
        return remote
    server = FakeXelaServer(layout="per_tip", rate_hz=100.0, profile=ctx.profile, seed=ctx.seed)
    server.start()
    ctx.fakes["xela"] = server
    ctx.cleanup.append(server.stop)
    cfg.url, cfg.fingertip_map = server.url, "per_tip"
    return XelaStream(cfg, profile=ctx.profile)


# ----- sim: the simulated world hands out the driver configs and seams -----
# With reader_isolation "process" the world and its devices run in a sim-world process (tasa_data/sim/host.py); each
# simulated device's error() then reports that process's death first, so the fault names it.
def watch_simulator(device: Any, sim: Any) -> Any:
    """Make `device.error()` report the simulated rig's failure first (its process died, its world stopped): the
    recorder's fault then names the sim-world process, not a cable, a server or a serial port. Returns `device`."""
    sim_error = getattr(sim, "error", None)
    if not callable(sim_error):
        return device
    own = device.error
    waited: list[bool] = []

    def error() -> BaseException | None:
        e = sim_error()
        if e is not None:
            return e
        mine = own()
        if mine is not None and not waited:
            # The device may notice a dead world first (its link closed): give the exit a moment to be seen, once.
            waited.append(True)
            deadline = time.monotonic() + 0.2
            while time.monotonic() < deadline:
                e = sim_error()
                if e is not None:
                    return e
                time.sleep(0.02)
        return mine

    with contextlib.suppress(AttributeError):
        setattr(device, "error", error)  # noqa: B010 (an instance attribute over the method)
    return device


def _leader_sim(ctx: RigContext, cfg: DynamixelLeaderConfig):
    from tasa_data.drivers.dynamixel.driver import DynamixelLeader

    sim = ctx.get_sim()
    shared = getattr(sim, "leader_counts_board", None)
    if _readers_apart(ctx) and callable(shared):
        from tasa_data.drivers.dynamixel.process import DynamixelLeaderProcess

        # The world keeps the leader's counts in shared memory; a fake chain in the reader process serves them.
        board, slot = shared()
        sim_cfg = sim.leader_config()
        kwargs = {"ids": sim_cfg.resolved_ids(ctx.profile), "seed": ctx.seed, "board": board, "slot": slot}
        remote = DynamixelLeaderProcess(
            sim_cfg,
            profile=ctx.profile,
            serial_factory=(f"{_FAKES}:shared_leader_chain", kwargs),
            pass_fds=(board["fd"],),
        )
        if remote.calibration is None and getattr(sim, "calibration", None) is not None:
            remote.set_calibration(sim.calibration)
        ctx.fakes["leader"] = remote.remote_fake()
        use = getattr(sim, "use_leader_chain", None)
        if callable(use):
            use(ctx.fakes["leader"])  # the sim's fault knobs reach the chain the reader reads
        return watch_simulator(remote, sim)
    leader = DynamixelLeader(sim.leader_config(), serial=sim.leader_serial(), profile=ctx.profile)
    cal = getattr(sim, "leader_calibration", None)
    if leader.calibration is None and cal is not None:
        leader.set_calibration(cal() if callable(cal) else cal)
    return watch_simulator(leader, sim)


def _allegro_sim(ctx: RigContext, cfg: AllegroConfig):
    from tasa_data.drivers.allegro.process import make_allegro_hand

    sim = ctx.get_sim()
    sim_cfg = sim.allegro_config()
    # The simulated hand is a Python thread too: 1 s, or wider where the rig config asks for it.
    sim_cfg.watchdog_s = max(cfg.watchdog_s, sim_cfg.watchdog_s, FAKE_ALLEGRO_WATCHDOG_S)
    sim_cfg.simulated = True
    return watch_simulator(make_allegro_hand(sim_cfg, profile=ctx.profile), sim)


def _xela_sim(ctx: RigContext, cfg: XelaConfig):
    from tasa_data.drivers.xela.driver import XelaStream

    sim = ctx.get_sim()
    if _readers_apart(ctx):
        from tasa_data.drivers.xela.process import XelaStreamProcess

        return watch_simulator(XelaStreamProcess(sim.xela_config(), profile=ctx.profile), sim)
    return watch_simulator(XelaStream(sim.xela_config(), profile=ctx.profile), sim)


# ----- camera: lerobot's OpenCV camera, or the deterministic fake for both fake and sim rigs -----
# With reader_isolation "process" the camera is read in a camera-reader process (recorders/camera_process.py).
def _camera_real(ctx: RigContext, cfg: CameraConfig):
    if _readers_apart(ctx):
        from tasa_data.recorders.camera_process import OPENCV_CAMERA, CameraProcess

        return CameraProcess(cfg, OPENCV_CAMERA)
    from tasa_data.recorders.camera import OpenCVCameraAdapter

    return OpenCVCameraAdapter(cfg)


def _camera_fake(ctx: RigContext, cfg: CameraConfig):
    if _readers_apart(ctx):
        from tasa_data.recorders.camera_process import FAKE_CAMERA, CameraProcess

        proc = CameraProcess(cfg, FAKE_CAMERA)
        ctx.fakes["camera"] = proc.remote_fake()
        return proc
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
