"""The simulated rig in a process of its own (`sim-world`), so the world and its devices keep real time.

`SimRig` in the recorder's process shares one GIL with every recorder thread: there its simulated hand streamed
well below its 333 Hz and its fake XELA server fell behind its 100 Hz (issue 17, item 2). `SimRigProcess` runs the
same `SimRig` (the MuJoCo world, the `SimulatedAllegro`, the `FakeXelaServer` and the operator or expert at the
leader) in `python -m tasa_data.drivers.reader_process`, the reader processes' runner: a fresh interpreter under
SCHED_FIFO priority 25 where permitted (`SIM_DEVICE_PRIORITY`, below the readers), a socketpair for requests,
and exit when its parent dies. The world couples the three devices, so they stay together in one process, and the
recorder reaches them over the same wire endpoints a real rig has:

- the simulated hand listens on its CAN link's socket path (`allegro_config()`), where the driver's PD process
  connects, as to a CAN adapter;
- the fake XELA server listens on a loopback port (`xela_config()`), where the XELA reader connects;
- the leader's servo counts go into a `SampleBoard` this proxy creates and passes by fd (`leader_counts_board()`);
  the fake chain in the leader's reader process serves them over its fake serial port;
- the ground truth, episode resets, the operator switch, success and stats are requests over the pipe (at most a
  few per tick, off the real-time path).

`SimRigProcess` has the `SimRig` interface the recorder uses; `allegro` and `xela` reach the fakes in the process
(`stop_streaming()`, `stall(2.0)`, `url`), and `error()` names the process when it died.
"""

from __future__ import annotations

import copy
import logging
import resource
import shutil
import sys
import time
from typing import Any

from tasa_data.drivers.board import SampleBoard, SlotSpec
from tasa_data.drivers.errors import DriverError
from tasa_data.drivers.reader_process import SIM_DEVICE_PRIORITY, ReaderHost, ReaderProcess
from tasa_data.hand import DEFAULT_PROFILE, HandProfile

__all__ = ["SIM_PROCESS_NAME", "SimHost", "SimRigProcess", "SimulatorError"]

log = logging.getLogger(__name__)

SIM_PROCESS_NAME = "sim-world"
_COUNTS_SLOT = "leader_counts"
# Building the world (MuJoCo's model compile, settling an object grasp) takes a few seconds on a busy host.
_START_TIMEOUT_S = 60.0
_RESET_TIMEOUT_S = 60.0
_SWITCH_INTERVAL_S = 0.001  # the GIL's hand-over interval in the sim-world process (Python's default: 5 ms)
_GT_TIMEOUT_S = 1.0  # a ground-truth request: a frame goes without ground truth rather than hold up the recorder


class SimulatorError(DriverError):
    """The simulated rig's process failed or died: the simulated devices stopped following the world."""


class SimHost(ReaderHost):
    """The sim-world process's side: a `SimRig` on its CAN link, serving the leader's counts and the requests."""

    _PARTS = ("allegro", "xela")

    def __init__(self, board: SampleBoard, counts: dict[str, Any], kwargs: dict[str, Any]) -> None:
        super().__init__(board)
        self.counts, self.kwargs = counts, kwargs
        self.rig: Any = None

    def start(self) -> dict[str, Any]:
        from tasa_data.sim.rig import SimRig

        # Several real-time threads share this process's GIL (the hand's 333 Hz stream, which steps the world; the
        # world's 100 Hz readout; the XELA server; the leader's counts): a thread waiting for it waits up to the
        # switch interval while another computes in Python, so a shorter one keeps their samples fresher.
        sys.setswitchinterval(_SWITCH_INTERVAL_S)
        rig = self.rig = SimRig(can_link=True, **self.kwargs)
        rig.serve_leader_counts(SampleBoard.attach(self.counts), _COUNTS_SLOT)
        rig.start()
        return {
            "leader_config": rig.leader_config(),
            "allegro_config": rig.allegro_config(),
            "xela_config": rig.xela_config(),
            "calibration": rig.calibration,
            "leader_ids": rig.leader_ids,
            "channel": rig.channel,
            "scratch": str(rig.scratch_dir),
        }

    def stop(self) -> None:
        if self.rig is not None:
            self.rig.stop()

    def error(self) -> BaseException | None:
        return None if self.rig is None else self.rig.error()

    def connected(self) -> bool:
        return self.rig is not None

    def _publish_latest(self) -> None:
        return None

    # ----- requests -----
    def op_error(self) -> str | None:
        e = self.error()
        return None if e is None else f"{type(e).__name__}: {e}"

    def op_ground_truth(self) -> dict[str, Any]:
        return self.rig.ground_truth()

    def op_ground_truth_at(self, t_ns: int) -> dict[str, Any] | None:
        return self.rig.ground_truth_at(t_ns)

    def op_reset_episode(self, seed: int | None) -> int:
        self.rig.reset_episode(seed=seed)
        return int(self.rig.seed)

    def op_set_operator_enabled(self, enabled: bool) -> None:
        self.rig.set_operator_enabled(enabled)

    def op_success(self) -> bool | None:
        return self.rig.success()

    def op_stats(self) -> dict[str, float]:
        st = dict(self.rig.stats())
        st.update(self.rig.allegro.stream_stats())
        st["process_cpu_s"] = time.process_time()  # the whole sim-world process: the world and the fakes' wire work
        ru = resource.getrusage(resource.RUSAGE_SELF)
        st["process_ctx_switches"] = float(ru.ru_nvcsw + ru.ru_nivcsw)  # its threads' wake-ups and preemptions so far
        return st

    def _part(self, part: str) -> Any:
        if part not in self._PARTS:
            raise SimulatorError(f"the simulated rig has no part {part!r} (parts: {', '.join(self._PARTS)})")
        return getattr(self.rig, part)

    def op_part_get(self, part: str, name: str) -> tuple[bool, Any]:
        value = getattr(self._part(part), name)
        return (True, None) if callable(value) else (False, value)

    def op_part_set(self, part: str, name: str, value: Any) -> None:
        setattr(self._part(part), name, value)

    def op_part_call(self, part: str, name: str, args: tuple[Any, ...], kwargs: dict[str, Any]) -> Any:
        obj = self._part(part)
        result = getattr(obj, name)(*args, **kwargs)
        # A fluent method (`xela.start()` returns the server) cannot cross the pipe, and the caller has the part.
        return None if result is obj else result


class _RemotePart:
    """One simulated device in the sim-world process (`sim.allegro`, `sim.xela`): attributes and methods by request,
    so fault injection (`sim.allegro.stop_streaming()`, `sim.xela.stall(2.0)`) reads as it does in-process."""

    def __init__(self, process: ReaderProcess, part: str) -> None:
        object.__setattr__(self, "_process", process)
        object.__setattr__(self, "_part", part)

    def __setattr__(self, name: str, value: Any) -> None:
        self._process.request("part_set", self._part, name, value)

    def __getattr__(self, name: str) -> Any:
        if name.startswith("_"):
            raise AttributeError(name)
        is_callable, value = self._process.request("part_get", self._part, name)
        if not is_callable:
            return value

        def call(*args: Any, **kwargs: Any) -> Any:
            return self._process.request("part_call", self._part, name, args, kwargs)

        return call

    def __repr__(self) -> str:
        return f"<simulated {self._part} in the {SIM_PROCESS_NAME} process, pid {self._process.pid}>"


class SimRigProcess:
    """`SimRig` in a `sim-world` process of its own; the same interface as far as the recorder uses it.

    `start()` / `stop()` / `with`; `allegro_config()`, `xela_config()`, `leader_config()` and
    `leader_counts_board()` for the drivers (no `leader_serial()`: the chain's counts cross by shared memory);
    `ground_truth()`, `ground_truth_at(t_ns)`, `reset_episode(seed)`, `set_operator_enabled()`, `success()`,
    `stats()`; `allegro` and `xela` (the fakes, by request), `chain` (the leader's fake chain once a reader
    serves it, `use_leader_chain`); `error()`: the process's death or its world's failure, named; `pid`.
    """

    def __init__(
        self,
        task: str = "self_touch",
        condition: dict | None = None,
        preset: str = "default",
        seed: int = 0,
        profile: HandProfile = DEFAULT_PROFILE,
        realtime_priority: int = SIM_DEVICE_PRIORITY,
    ) -> None:
        from tasa_data.datasets.tasks import get_task

        self.task = get_task(task)
        self.condition = self.task.validate(condition)  # a bad condition fails here, before a process starts
        self.preset, self.profile, self.seed = preset, profile, int(seed)
        self.where = f"simulated rig ({self.task.name}: MuJoCo world, simulated Allegro hand, fake XELA server, leader)"
        self._proc = ReaderProcess(
            SIM_PROCESS_NAME, "tasa_data.sim.host:SimHost", [], self.where, SimulatorError, realtime_priority
        )
        self._counts: SampleBoard | None = None
        self._info: dict[str, Any] = {}
        self._error: BaseException | None = None
        self.allegro = _RemotePart(self._proc, "allegro")
        self.xela = _RemotePart(self._proc, "xela")
        self.chain: Any = None
        self.ground_truth_missed = 0  # ground-truth requests that went unanswered (those frames have none)
        self.calibration: Any = None
        self.leader_ids: tuple[int, ...] = ()
        self.channel = ""
        self.scratch = ""  # the rig's folder in the temp folder, which the world's process made

    # ----- lifecycle -----
    def start(self) -> SimRigProcess:
        """Start the sim-world process and wait until its world runs and its devices listen."""
        if self._proc.running:
            return self
        self._error = None
        n_ids = self.profile.n_joints
        counts = self._counts = SampleBoard([SlotSpec(_COUNTS_SLOT, (n_ids,), "int64")])
        kwargs = {
            "task": self.task.name,
            "condition": dict(self.condition),
            "preset": self.preset,
            "seed": self.seed,
            "profile": self.profile,
        }
        try:
            info = self._proc.start((counts.describe(), kwargs), extra_fds=(counts.fd,), timeout_s=_START_TIMEOUT_S)
        except BaseException:
            counts.close()
            self._counts = None
            raise
        self._info = info
        self.calibration = info["calibration"]
        self.leader_ids = tuple(info["leader_ids"])
        self.channel = info["channel"]
        self.scratch = str(info["scratch"])
        log.info("simulated rig running in the %s process (pid %s)", SIM_PROCESS_NAME, self._proc.pid)
        return self

    def stop(self) -> None:
        """Stop the world and its devices, and the process; idempotent."""
        self._proc.stop()
        if self.scratch:  # the rig's folder (its CAN link's socket, calibration): gone too if the process was killed
            shutil.rmtree(self.scratch, ignore_errors=True)
        if self._counts is not None:
            self._counts.close()
            self._counts = None

    def __enter__(self) -> SimRigProcess:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    @property
    def pid(self) -> int | None:
        """The sim-world process's pid while it runs."""
        return self._proc.pid

    def error(self) -> BaseException | None:
        """Why the simulated devices stopped, naming the sim-world process (it died, or its world failed), else None.

        Cheap (a waitpid and a shared-memory read): the recorder asks at every tick, through each simulated
        device's error().
        """
        if self._error is not None or not self._proc.running:
            return self._error
        code = self._proc.exit_code()
        if code is not None:
            how = f"killed by signal {-code}" if code < 0 else f"exit code {code}"
            self._error = SimulatorError(
                f"the {SIM_PROCESS_NAME} process (pid {self._proc.pid}) running the {self.where} died ({how}): the "
                "simulated devices stopped; start a new session"
            )
        elif self._proc.status()[0]:
            try:
                why = self._proc.request("error")
            except SimulatorError as e:
                why = str(e)
            self._error = SimulatorError(f"the {self.where} stopped in the {SIM_PROCESS_NAME} process: {why}")
        return self._error

    # ----- what the recorder builds its drivers from -----
    def _config(self, key: str) -> Any:
        if key not in self._info:
            raise SimulatorError(f"the {self.where} is not started: call start() first")
        return copy.deepcopy(self._info[key])  # the backends adjust their copy (watchdog, baud rate)

    def leader_config(self) -> Any:
        """DynamixelLeaderConfig for the fake chain that serves `leader_counts_board()`."""
        return self._config("leader_config")

    def allegro_config(self) -> Any:
        """AllegroConfig for the simulated hand on its CAN link (`simulated=True`: a watchdog trip says it fell
        behind, not that a cable is loose)."""
        return self._config("allegro_config")

    def xela_config(self) -> Any:
        """XelaConfig pointing at the fake XELA server in the sim-world process."""
        return self._config("xela_config")

    def leader_serial(self) -> Any:
        raise SimulatorError(
            f"the {self.where} runs in the {SIM_PROCESS_NAME} process: its leader is reached through "
            "leader_counts_board() (reader_isolation 'process'); use SimRig for an in-process serial"
        )

    def leader_counts_board(self) -> tuple[dict[str, Any], str]:
        """The leader's servo counts in shared memory (renewed in the sim-world process as the operator moves): (the
        board's `describe()`, its slot), for a fake chain in the leader's reader process (pass the board's fd)."""
        if self._counts is None:
            raise SimulatorError(f"the {self.where} is not started: call start() first")
        return self._counts.describe(), _COUNTS_SLOT

    def use_leader_chain(self, chain: Any) -> None:
        """The chain the recorder's leader reads (in its reader process): `self.chain` for fault injection."""
        self.chain = chain

    # ----- simulator side -----
    def ground_truth(self) -> dict:
        """Latest ground truth (see `SimRig.ground_truth`)."""
        return self._proc.request("ground_truth")

    def ground_truth_at(self, t_ns: int) -> dict | None:
        """The ground truth current at monotonic t_ns (see `SimRig.ground_truth_at`); None also when the process
        does not answer within 1 s (the frame then has no ground truth; a dead process faults through error())."""
        try:
            return self._proc.request("ground_truth_at", int(t_ns), timeout=_GT_TIMEOUT_S)
        except SimulatorError as e:
            self.ground_truth_missed += 1
            if self.ground_truth_missed in (1, 10, 100) or self.ground_truth_missed % 1000 == 0:
                log.warning("no ground truth for t=%d ns (%d missed so far): %s", t_ns, self.ground_truth_missed, e)
            return None

    def reset_episode(self, seed: int | None = None) -> None:
        """A new operator episode / object trial, built in the sim-world process while the old world runs."""
        self.seed = int(self._proc.request("reset_episode", seed, timeout=_RESET_TIMEOUT_S))

    def set_operator_enabled(self, enabled: bool) -> None:
        """Off: the leader holds still where it is."""
        self._proc.request("set_operator_enabled", bool(enabled))

    def success(self) -> bool | None:
        """The object task's success predicate so far (None for self-touch)."""
        return self._proc.request("success")

    def stats(self) -> dict[str, float]:
        """`SimRig.stats()` plus the simulated hand's stream figures (`rate_hz`, `late_sets`, ...) and the sim-world
        process's CPU s since it started (`process_cpu_s`: the world, the fakes' wire work and the requests)."""
        return self._proc.request("stats")
