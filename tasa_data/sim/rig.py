"""The simulated rig: the MuJoCo world behind the three wire-level fakes, so the real drivers run unchanged.

`SimRig` owns a fake Dynamixel chain (the leader, moved by the operator through the leader calibration's
`follower_to_counts`), a `SimulatedAllegro` on its own CAN link or virtual channel, and a `FakeXelaServer`
whose frames are the world's taxel counts. The recorder builds its drivers from `leader_config()` +
`leader_serial()`, `allegro_config()` and `xela_config()` exactly as for a real rig, and reads the
simulator's ground truth beside them (`ground_truth()`, or `ground_truth_at(t_ns)` for the entry current at
a past instant, e.g. a tick's, when the reading thread runs late).

One integrator: the joints are MuJoCo's. The world runs in torque mode (`MujocoWorld(mode="torque")`);
the simulated hand hands it the motor torque of the PWM the driver's PD loop sent (`set_dynamics`), held
over each interval the hand integrates, and reports back the world's joint state. So the driver's own PD
loop (in its process, over the CAN link) closes on MuJoCo's joints, contact and objects included.

The operator stays a person at the leader: self-touch has the planned operator (`Operator`), object tasks
the expert (`tasa_data.sim.expert.Expert`, no DART noise: a recorded session is a person's demonstration),
which reads the world's state and moves the leader.

Threads (owned and stopped by the rig): `sim-world` reads the taxels and the ground truth at the tactile
rate (and runs the object expert), each time just after one of the hand's position sets; `sim-operator` keeps
the self-touch plan ahead of real time; the fakes run their own, and the hand's thread steps the world. A thread
that dies is kept for `error()`.

Where it runs: `tasa-record --rig sim` does not build this class in the recorder's process (whose GIL every
recorder thread shares: there the simulated hand streamed far below its 333 Hz). `tasa_data.sim.host.SimRigProcess`
runs it in a `sim-world` process of its own, at SCHED_FIFO where permitted, the leader's counts served into a board
made by the recorder (`serve_leader_counts`). `--devices.reader_isolation thread` and the LeRobot plugins
(`lerobot_devices/shared_sim.py`) keep it in the caller's process.
"""

from __future__ import annotations

import bisect
import collections
import logging
import math
import shutil
import tempfile
import threading
import time
import uuid
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from tasa_data.datasets.tasks import get_task
from tasa_data.hand import DEFAULT_PROFILE, PWM_GLOBAL_MAX, HandProfile
from tasa_data.sim.operator import Operator
from tasa_data.sim.presets import SimPreset, get_preset
from tasa_data.sim.streams import episode_rng

if TYPE_CHECKING:
    from tasa_data.drivers.allegro.can_link import CanLinkBus

log = logging.getLogger(__name__)

_PLAN_CHUNK_S = 60.0  # the operator plans this much ahead at a time
_PLAN_AHEAD_S = 20.0  # and starts the next chunk when less than this is left
_LEADER_BAUD = 1_000_000
# The shared leader counts are renewed when the operator's target moves: by the world loop itself when the expert sets
# one (100 Hz); by the sim-leader thread just after each plan step's boundary for a scripted plan, at once after a reset
# or toggle, and at least this often.
_LEADER_IDLE_S = 0.05
_LEADER_COUNTS_SLOT = "leader_counts"
_SIM_WATCHDOG_S = 1.0
# The driver's damping on the simulated hand (PWM counts per rad/s; the vendor's defaults are 15..30). Its PD runs at
# 333 Hz on filtered joints, which carries far less damping than the world's continuous servo (preset
# damping_nms_per_rad x pwm_per_nm = 72): from about 50 on, a held pinch shakes loose.
_SIM_KD_PWM = 30.0
# After a reset the world holds still this long (wall s) while the drivers catch up with the new trial's teleported
# joints and grip command: the leader's new counts reach the PD target, and the PD loop's filtered joints and velocity
# settle on the jump. Stepped at once, the PD loop's first periods (the old target, the jump read as a velocity) kick
# the fingers and fling a freshly gripped object out of the hand.
_RESET_HOLD_S = 0.25
_ALIGN_WAIT_S = 0.004  # the world's readout waits at most this for the hand's next position set (one 3 ms period)
# Ground truth kept for ground_truth_at(): at least 3 s at the world's nominal rate, with margin for the world
# loop's catch-up bursts on a loaded host.
_GT_HISTORY_S = 4.0


class SimRig:
    """A simulated TaSA rig: leader, Allegro and XELA fakes driven by one MuJoCo world."""

    def __init__(
        self,
        task: str = "self_touch",
        condition: dict | None = None,
        preset: str | SimPreset = "default",
        seed: int = 0,
        profile: HandProfile = DEFAULT_PROFILE,
        can_link: bool = True,
    ):
        self.task = get_task(task)
        self.condition = self.task.validate(condition)
        self.preset = get_preset(preset)
        self.profile = profile
        self.seed = int(seed)
        self._lock = threading.RLock()  # guards the world against the fakes' threads
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._tmp = Path(tempfile.mkdtemp(prefix="tasa-simrig-"))
        self.channel = f"tasa-sim-{uuid.uuid4().hex[:12]}"  # one virtual CAN channel per rig instance
        # The simulated hand listens on a CAN link (a socket) so the driver's PD loop can run in its own process,
        # as at a real rig; can_link=False puts it on an in-process python-can virtual bus instead.
        self.can_link = bool(can_link)
        self._hand_socket = str(self._tmp / "hand.sock")
        self._link_bus: CanLinkBus | None = None
        self._operator_enabled = True
        self._counts_key: bytes | None = None  # the target whose leader counts are cached (_leader_counts)
        self._target_moved = threading.Event()  # a reset or toggle changed the target (the expert publishes its own)
        self._counts_lock = threading.Lock()  # one target at a time into the leader's counts board
        self._counts_cache: list[int] = []
        self._hold_until = 0.0  # monotonic s: the world holds still until then after a reset (reset_episode)
        self._started = False
        self._active_idx = list(profile.active_joint_indices)
        self._cpu_s = 0.0  # CPU time the world took (stepping and readout), for stats()
        self._sim_s = 0.0  # simulated time since start / the last reset
        self._counts_board: Any = None  # the leader's counts in shared memory (leader_counts_board())
        self._counts_slot = _LEADER_COUNTS_SLOT
        self._error: BaseException | None = None  # what stopped one of the rig's threads (error())
        self._build_world(self.seed)
        self._build_fakes()

    # ----- construction -----
    def _build_world(self, seed: int) -> None:
        from tasa_data.sim.mujoco.world import MujocoWorld

        self.world = MujocoWorld(self.task.name, self.condition, self.profile, self.preset, mode="torque", seed=seed)
        self._expert = None
        self._operator = None
        if self.world.spec is not None:
            from tasa_data.sim.expert import Expert

            self._expert = Expert(self.world)  # gripped and settled at construction
            self._plan = self.world.q_cmd[None].copy()
        else:
            self._operator = Operator(self.profile, self.preset, episode_rng(seed, "operator"))
            self._plan = self._operator.plan(_PLAN_CHUNK_S, start=self.profile.home_pose)
            self.world.reset(self._plan[0], seed=seed)
        self._plan_lock = threading.Lock()
        self._target = self._plan[0].copy()  # the leader's current follower target
        self._owed_s = 0.0  # time the hand integrated that is not yet a whole physics step
        self._q16 = self.profile.expand_targets(self.world.q)
        self._qd16 = np.zeros_like(self._q16)
        self._t0 = time.monotonic()
        zeros = np.zeros((1, *self.profile.tactile_shape))
        self._raw = self.world.sensor.read(zeros)[0]
        self._gt = self._ground_truth_of(None)
        # A new history per world: ground truth from before a reset is never returned for a time after it.
        maxlen = max(2, math.ceil(self.preset.tactile_hz * _GT_HISTORY_S))
        self._gt_history: collections.deque[dict] = collections.deque([self._gt], maxlen=maxlen)

    def _build_fakes(self) -> None:
        from tasa_data.drivers.allegro.fake import SimulatedAllegro
        from tasa_data.drivers.dynamixel.calibration import LeaderCalibration
        from tasa_data.drivers.dynamixel.fake import FakeDynamixelChain
        from tasa_data.drivers.xela.fake import FakeXelaServer

        prof = self.profile
        self.leader_ids = tuple(range(1, prof.n_joints + 1))
        self.chain = self._local_chain = FakeDynamixelChain(self.leader_ids, seed=self.seed)
        # A calibration like tasa-calibrate's: horns at 180 deg (count 2048) for follower 0, same direction.
        self.calibration = LeaderCalibration(
            id=f"sim-{self.seed}",
            signs=(1.0,) * prof.n_joints,
            offsets=(float(np.pi),) * prof.n_joints,
            scales=(1.0,) * prof.n_joints,
            servo_ids=self.leader_ids,
            joint_names=prof.joint_names,
        )
        self.calibration_path = self.calibration.save(self._tmp / "leader_calibration.json")
        self.chain.set_position_source(self._leader_counts)
        if self.can_link:
            from tasa_data.drivers.allegro.can_link import CanLinkBus

            self._link_bus = CanLinkBus(self._hand_socket)
        # PWM to torque as on a V4 at 12 V (hardware.md: PWM = torque x 1200), the world's scale for its servo's caps.
        self.allegro = SimulatedAllegro(
            self.channel, interface="virtual", handedness=prof.handedness, profile=prof,
            initial_q=self._q16, seed=self.seed, bus=self._link_bus,
            max_torque_nm=PWM_GLOBAL_MAX / self.preset.pwm_per_nm,
        )  # fmt: skip
        self.allegro.set_dynamics(self._dynamics)
        self.xela = FakeXelaServer(
            layout="per_tip", rate_hz=self.preset.tactile_hz, source=self._xela_source, profile=prof, seed=self.seed
        )

    # ----- hooks the fakes call (their threads) -----
    def _leader_counts(self, t: float) -> list[int]:
        if self._operator_enabled:
            with self._plan_lock:
                if self._expert is not None:
                    target = self._target
                else:
                    k = int((t - self._t0) * self.preset.command_hz)
                    target = self._plan[min(max(k, 0), len(self._plan) - 1)]
                self._target = target
        # The counts of the last target again while it holds (an in-process chain asks at its read rate, the expert
        # moves the target at 100 Hz and a held plan step lasts 10 ms).
        key = self._target.tobytes()
        if key != self._counts_key:  # the counts before the key: a thread that sees the new key sees its counts
            self._counts_cache = [int(c) for c in self.calibration.follower_to_counts(self._target)]
            self._counts_key = key
        return list(self._counts_cache)

    def _dynamics(self, tau16: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
        """The hand's integrator hook (its thread, its lock held): step the world dt under the motor torque.

        Whole physics steps only; the remainder is carried to the next call, so world time follows the hand's.
        """
        c0 = time.thread_time()
        with self._lock:
            w = self.world
            if time.monotonic() < self._hold_until:  # a fresh trial settling in the drivers: no time passes yet
                self._cpu_s += time.thread_time() - c0
                return self._q16.copy(), self._qd16.copy()
            self._owed_s += dt
            n = int(self._owed_s / w.params.timestep_s + 1e-9)
            if n > 0:
                self._owed_s -= n * w.params.timestep_s
                w.step(torque=np.asarray(tau16, dtype=np.float64)[self._active_idx], physics_steps=n)
                self._sim_s += n * w.params.timestep_s
                self._q16[self._active_idx] = w.q
                self._qd16[self._active_idx] = w.qdot
            q, qd = self._q16.copy(), self._qd16.copy()
            self._cpu_s += time.thread_time() - c0
        return q, qd

    def _xela_source(self, t: float) -> np.ndarray:
        return self._raw

    # ----- threads -----
    def _world_loop(self) -> None:
        period = 1.0 / self.preset.tactile_hz
        next_t = time.monotonic()
        while not self._stop.is_set():
            c0 = time.thread_time()
            with self._lock:
                obs = self.world.observe()
                expert = self._expert
                moved = expert is not None and self._operator_enabled and time.monotonic() >= self._hold_until
                if expert is not None and moved:
                    target = expert.command()
                    with self._plan_lock:
                        self._target = target
                self._raw = obs.raw
                self._gt = self._ground_truth_of(obs)
                self._gt_history.append(self._gt)
                self._cpu_s += time.thread_time() - c0
            board = self._counts_board
            if moved and board is not None:  # off the world's lock, which the hand's period waits for
                self._publish_leader_counts(board)  # from here: no sim-leader wake-up a command
            next_t += period
            delay = next_t - time.monotonic()
            if delay < -0.5:  # far behind (a loaded host): skip ahead instead of bursting
                next_t = time.monotonic()
            self._stop.wait(max(0.0, delay))
            # Start right after the hand's next position set (at most one stream period later): the readout and the
            # expert then hold this process's GIL in the 3 ms before the set after it, not while one is due.
            sent = self.allegro.poses_sent
            sent.clear()
            sent.wait(_ALIGN_WAIT_S)

    def _leader_counts_loop(self) -> None:
        board = self._counts_board
        while not self._stop.is_set():
            self._target_moved.clear()  # before the read: a target set meanwhile wakes the wait below at once
            self._publish_leader_counts(board)
            self._target_moved.wait(self._until_next_target())

    def _publish_leader_counts(self, board: Any) -> None:
        """The operator's target now as leader counts into the board. The target is read and published under one lock,
        so of the world loop (which publishes after each expert target it sets) and the sim-leader thread, the last to
        publish stores the newest target."""
        with self._counts_lock:
            counts = np.asarray(self._leader_counts(time.monotonic()), dtype=np.int64)
            board.publish(self._counts_slot, counts, time.monotonic_ns())

    def _until_next_target(self) -> float:
        """How long the leader's counts hold (s): to just after the scripted plan's next step, or `_LEADER_IDLE_S`
        where the expert sets each target (the world loop then publishes each one itself)."""
        if self._expert is not None or not self._operator_enabled:
            return _LEADER_IDLE_S
        hz = self.preset.command_hz
        now = time.monotonic()
        k = math.floor((now - self._t0) * hz)
        due = self._t0 + (max(k, -1) + 1) / hz  # in a reset's hold (_t0 ahead) the plan's first step at _t0
        return min(_LEADER_IDLE_S, max(0.0, due - now) + 1e-4)

    def leader_counts_board(self) -> tuple[dict[str, Any], str]:
        """The leader's servo counts in shared memory, for a fake chain in another process (the leader's reader
        process, which gets the board's fd with `pass_fds`): (the board's `describe()`, its slot). The
        `sim-leader` thread renews them whenever the operator's target moves, from the same source as the in-process
        chain's."""
        if self._counts_board is None:
            from tasa_data.drivers.board import SampleBoard, SlotSpec

            board = SampleBoard([SlotSpec(_LEADER_COUNTS_SLOT, (len(self.leader_ids),), "int64")])
            board.publish(_LEADER_COUNTS_SLOT, np.asarray(self._leader_counts(time.monotonic())), time.monotonic_ns())
            self._counts_board = board
            if self._started:
                self._start_thread("sim-leader", self._leader_counts_loop)
        return self._counts_board.describe(), self._counts_slot

    def use_leader_chain(self, chain: Any) -> None:
        """The chain the recorder's leader actually reads, when it is not `self.chain` (the leader's reader process
        serves `leader_counts_board()` from a chain of its own): fault injection (`self.chain`) then reaches it.
        `leader_serial()` keeps the in-process chain."""
        self.chain = chain

    def serve_leader_counts(self, board: Any, slot: str = _LEADER_COUNTS_SLOT) -> None:
        """Renew the leader's counts in `board`'s int64 `slot` (one per servo id) as the operator moves: a
        board made elsewhere (the sim-world process gets the recorder's by fd, `tasa_data.sim.host`), which this rig
        then owns and closes at stop()."""
        board.spec(slot)  # raises for a slot the board does not have
        self._counts_slot = slot
        board.publish(slot, np.asarray(self._leader_counts(time.monotonic())), time.monotonic_ns())
        self._counts_board = board
        if self._started:
            self._start_thread("sim-leader", self._leader_counts_loop)

    def error(self) -> BaseException | None:
        """The exception that stopped one of the rig's threads (the world, the operator, the leader counts), else
        None: the simulated devices then no longer follow the world."""
        return self._error

    def _start_thread(self, name: str, fn) -> None:
        def run() -> None:
            try:
                fn()
            except BaseException as e:  # kept for error(): a dead world thread must not go unnoticed
                log.exception("simulated rig thread %s failed", name)
                self._error = e

        th = threading.Thread(target=run, name=name, daemon=True)
        th.start()
        self._threads.append(th)

    def _operator_loop(self) -> None:
        while not self._stop.wait(1.0):
            if self._operator is None:
                continue
            operator = self._operator
            with self._plan_lock:
                left = len(self._plan) / self.preset.command_hz - (time.monotonic() - self._t0)
                last = self._plan[-1].copy()
            if left < _PLAN_AHEAD_S:
                more = operator.plan(_PLAN_CHUNK_S, start=last)
                with self._plan_lock:
                    self._plan = np.concatenate([self._plan, more])

    def _ground_truth_of(self, obs) -> dict:
        n = self.profile.n_tactile
        if obs is None:
            tips = self.profile.n_tips
            return {
                "contact": np.zeros(tips, dtype=bool),
                "external_contact": np.zeros(tips, dtype=bool),
                "self_force": np.zeros(n, dtype=np.float32),
                "external_force": np.zeros(n, dtype=np.float32),
                "self_force_n": np.zeros(tips, dtype=np.float32),
                "timestamp_ns": time.monotonic_ns(),
            }
        return {
            "contact": obs.taxels.self_contact.copy(),
            "external_contact": obs.taxels.external_contact.copy(),
            "self_force": obs.self_counts.reshape(n).astype(np.float32),
            "external_force": obs.external_counts.reshape(n).astype(np.float32),
            "self_force_n": obs.taxels.self_normal_n.astype(np.float32),
            "timestamp_ns": time.monotonic_ns(),
        }

    # ----- lifecycle -----
    def start(self) -> SimRig:
        if self._started:
            return self
        self._stop.clear()
        self.xela.start()
        self.allegro.start()
        self._t0 = time.monotonic()
        self._wall0, self._cpu_s, self._sim_s = time.monotonic(), 0.0, 0.0
        for name, fn in (("sim-world", self._world_loop), ("sim-operator", self._operator_loop)):
            self._start_thread(name, fn)
        if self._counts_board is not None:
            self._start_thread("sim-leader", self._leader_counts_loop)
        self._started = True
        log.info("simulated rig started: task %s, preset %s, seed %d, CAN channel %s, XELA %s",
                 self.task.name, self.preset.name, self.seed, self.channel, self.xela.url)  # fmt: skip
        return self

    def stop(self) -> None:
        self._stop.set()
        for th in self._threads:
            th.join(timeout=5.0)
        self._threads.clear()
        if self._started:
            self.allegro.stop()
            self.xela.stop()
        self._started = False
        if self._link_bus is not None:
            self._link_bus.shutdown()
            self._link_bus = None
        if self._counts_board is not None:
            self._counts_board.close()
            self._counts_board = None
        shutil.rmtree(self._tmp, ignore_errors=True)

    def __enter__(self) -> SimRig:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    # ----- what the recorder builds its drivers from -----
    def leader_config(self):
        """DynamixelLeaderConfig for the fake chain (use with `leader_serial()`)."""
        from tasa_data.drivers.dynamixel.driver import DynamixelLeaderConfig

        return DynamixelLeaderConfig(
            port="sim://leader", baudrate=_LEADER_BAUD, ids=self.leader_ids, read_hz=200.0,
            calibration_path=str(self.calibration_path), latency_timer_ms=1.0,
        )  # fmt: skip

    def leader_serial(self):
        """The fake serial object for `DynamixelLeader(config, serial=...)`."""
        return self._local_chain.serial()

    def allegro_config(self):
        """AllegroConfig for this rig's simulated hand: its CAN link (PD loop in its own process by default), or
        its own virtual CAN channel with can_link=False.

        The PD gains are the world's: kp the preset's servo stiffness in PWM counts (`sim_follower_gains()`), so the
        driver's loop grips as hard as the servo the generator, the expert and the rollouts step (at the driver's
        default kp of 600 a held pencil lead sat at the hold threshold and slipped out). The watchdog is looser than a
        real rig's (15 ms): the simulated hand's thread shares a possibly loaded host with the world, and a late
        frame here is the host's fault, not a cable's.
        """
        from tasa_data.drivers.allegro.driver import AllegroConfig

        interface, bus_kwargs = "virtual", {}
        if self.can_link:
            from tasa_data.drivers.allegro.can_link import INTERFACE

            interface, bus_kwargs = INTERFACE, {"peer": self._hand_socket}
        kp, kd = self.sim_follower_gains()
        return AllegroConfig(
            interface=interface, channel=self.channel, bus_kwargs=bus_kwargs, handedness=self.profile.handedness,
            watchdog_s=_SIM_WATCHDOG_S, simulated=True, kp=kp, kd=kd,
        )  # fmt: skip

    @property
    def scratch_dir(self) -> Path:
        """The rig's folder in the temp folder (the CAN link's socket, the leader's calibration); stop() removes it."""
        return self._tmp

    def sim_follower_gains(self) -> tuple[float, float]:
        """(kp PWM/rad, kd PWM s/rad) for the driver on this rig: kp the world servo's stiffness in PWM counts, kd what
        the driver's 333 Hz loop carries stably (`_SIM_KD_PWM`)."""
        return self.preset.kp_nm_per_rad * self.preset.pwm_per_nm, _SIM_KD_PWM

    def xela_config(self):
        """XelaConfig pointing at this rig's fake XELA server (start the rig first: the port is chosen then)."""
        from tasa_data.drivers.xela.driver import XelaConfig

        return XelaConfig(url=self.xela.url, fingertip_map="per_tip")

    # ----- simulator side -----
    def ground_truth(self) -> dict:
        """Latest ground truth: `contact`, `external_contact` (tips,), noiseless `self_force` and
        `external_force` (n_tactile, counts like observation.tactile), `timestamp_ns` (monotonic)."""
        with self._lock:
            return dict(self._gt)

    def ground_truth_at(self, t_ns: int) -> dict | None:
        """The ground truth current at monotonic time t_ns: the newest entry with `timestamp_ns` <= t_ns (the
        same content as `ground_truth()`), from the last few seconds since the last reset; the newest entry
        for a t_ns after every entry; None if t_ns is before every entry kept (too old, or before the reset)."""
        with self._lock:
            history = self._gt_history
            # Timestamps increase along the deque: one monotonic clock, appended under this lock.
            i = bisect.bisect_right(history, t_ns, key=lambda gt: gt["timestamp_ns"])
            return None if i == 0 else dict(history[i - 1])

    def reset_episode(self, seed: int | None = None) -> None:
        """A new operator episode / object trial (seed: the episode's; default the next one)."""
        self.seed = self.seed + 1 if seed is None else int(seed)
        # The new world is built off the lock (compiling the model and settling the grasp take a while, and the
        # hand's thread must keep stepping the old one meanwhile), then swapped in.
        fresh = SimRig.__new__(SimRig)
        fresh.task, fresh.condition, fresh.preset, fresh.profile = self.task, self.condition, self.preset, self.profile
        fresh._build_world(self.seed)
        with self._lock, self._plan_lock:
            for name in ("world", "_expert", "_operator", "_plan", "_target", "_owed_s", "_q16", "_qd16", "_t0",
                         "_raw", "_gt", "_gt_history"):  # fmt: skip
                setattr(self, name, getattr(fresh, name))
            q16 = self._q16.copy()
            self._hold_until = time.monotonic() + _RESET_HOLD_S
            self._t0 = self._hold_until  # the operator's plan starts once the world moves
        self._target_moved.set()  # the new trial's first target to the leader now
        # Outside the world lock: the hand's thread holds its own lock while it steps the world.
        self.allegro.set_q(q16)

    def stats(self) -> dict[str, float]:
        """Since start: simulated s, wall s, the world's CPU s (stepping + readout) and the real-time factor
        (simulated s per CPU s: the headroom on one core)."""
        with self._lock:
            wall = time.monotonic() - getattr(self, "_wall0", time.monotonic())
            return {
                "sim_s": self._sim_s,
                "wall_s": wall,
                "world_cpu_s": self._cpu_s,
                "realtime_factor": self._sim_s / max(self._cpu_s, 1e-9),
            }

    def set_operator_enabled(self, enabled: bool) -> None:
        """Off: the leader holds still where it is (policy rollouts command the hand directly)."""
        self._operator_enabled = bool(enabled)
        self._target_moved.set()

    def success(self) -> bool | None:
        """The object task's success predicate so far (None for self-touch)."""
        with self._lock:
            return None if self.world.spec is None else bool(self.world.success)
