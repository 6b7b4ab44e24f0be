"""The fake rig's scripted devices, and the factories a device's reader process calls to build its fake there.

With the readers in processes of their own (`reader_isolation` "process"), the fake XELA server and the fake
leader chain run inside the reader's process too, so a fake rig's devices share no GIL with the recorder (a
real rig's devices never do). The backends (`builtin_backends.py`) name these factories by "module:name"; the
reader process imports this module (numpy and the fakes only) and calls them. The fake rig's simulated hand
gets a process of its own the same way (`SimulatedHandHost`), so all three fake devices keep their rates
whatever the recorder's threads do.
"""

from __future__ import annotations

import contextlib
import math
import os
from collections.abc import Callable
from typing import Any

import numpy as np

from tasa_data.drivers.board import SampleBoard
from tasa_data.drivers.reader_process import ReaderHost
from tasa_data.hand import HandProfile


def fake_leader_calibration(profile: HandProfile, ids: tuple[int, ...]) -> Any:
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


def scripted_leader_chain(ids: tuple[int, ...], seed: int, profile: HandProfile) -> tuple[Any, Any]:
    """A fake chain moved by the scripted operator through the identity calibration: (chain, its serial)."""
    from tasa_data.drivers.dynamixel.fake import FakeDynamixelChain

    chain = FakeDynamixelChain(ids, seed=seed)
    cal = fake_leader_calibration(profile, ids)
    motion = scripted_operator(profile, seed)
    chain.set_position_source(lambda t: [int(c) for c in cal.follower_to_counts(motion(t))])
    return chain, chain.serial()


def shared_leader_chain(ids: tuple[int, ...], seed: int, board: dict[str, Any], slot: str) -> tuple[Any, Any]:
    """A fake chain whose positions are the counts another process (the simulated world) keeps in `board`'s
    `slot` (int64, one per id): (chain, its serial). Before the first count the servos read 0."""
    from tasa_data.drivers.board import SampleBoard
    from tasa_data.drivers.dynamixel.fake import FakeDynamixelChain

    counts = SampleBoard.attach(board)
    buf = np.zeros(len(ids), dtype=np.int64)
    chain = FakeDynamixelChain(ids, seed=seed)

    def positions(_t: float) -> list[int]:
        counts.read_into(slot, buf)
        return [int(c) for c in buf]

    chain.set_position_source(positions)
    return chain, chain.serial()


class SimulatedHandHost(ReaderHost):
    """The fake rig's `SimulatedAllegro` in a process of its own, listening on its CAN link's socket path.

    Started through `ReaderProcess` like a reader (the same start-up, stop and parent-death handling), it reads
    nothing into shared memory: the hand's driver (the PD process) talks to it over the link, and the recorder
    reaches it as a `RemoteFake` (`stop_streaming()` and the other fault knobs).
    """

    def __init__(self, board: SampleBoard, socket_path: str, kwargs: dict[str, Any]) -> None:
        super().__init__(board)
        self.socket_path, self.kwargs = socket_path, kwargs
        self._link: Any = None

    def start(self) -> dict[str, Any]:
        from tasa_data.drivers.allegro.can_link import CanLinkBus
        from tasa_data.drivers.allegro.fake import SimulatedAllegro

        self._link = CanLinkBus(self.socket_path)
        self.fake = SimulatedAllegro(bus=self._link, **self.kwargs)
        self.fake.start()
        return {}

    def stop(self) -> None:
        if self.fake is not None:
            self.fake.stop()
        if self._link is not None:
            self._link.shutdown()
            self._link = None
        # The recorder made a folder for this socket alone; when the recorder was killed, its own cleanup never
        # ran, so the hand's process (which outlives it until it sees itself orphaned) removes the folder, if empty.
        with contextlib.suppress(OSError):
            os.rmdir(os.path.dirname(self.socket_path))

    def error(self) -> BaseException | None:
        return None

    def connected(self) -> bool:
        return self.fake is not None

    def _publish_latest(self) -> None:
        return None
