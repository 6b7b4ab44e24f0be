"""Security hygiene: nothing is unpickled, nothing listens beyond loopback, writes stay in the dataset root,
and the XELA client refuses messages larger than its bound."""

from __future__ import annotations

import ast
import contextlib
import os
import socket
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from reliability.paths import is_within, snapshot, written_outside  # noqa: E402
from tasa_data.datasets import sidecar  # noqa: E402
from tasa_data.hand import DEFAULT_PROFILE, TIMING_STREAMS, timing_key  # noqa: E402

PACKAGE = ROOT / "tasa_data"
PICKLE_ALLOWED = {PACKAGE / "datasets" / "import_pickle.py"}


def _calls(tree: ast.AST):
    for node in ast.walk(tree):
        if isinstance(node, ast.Call):
            f = node.func
            if isinstance(f, ast.Attribute) and isinstance(f.value, ast.Name):
                yield node, f.value.id, f.attr


def _kw(node: ast.Call, name: str):
    for k in node.keywords:
        if k.arg == name:
            return k.value
    return None


def _is_const(node, value) -> bool:
    return isinstance(node, ast.Constant) and node.value is value


def test_nothing_in_the_package_unpickles_outside_the_pickle_importer():
    problems = []
    for path in sorted(PACKAGE.rglob("*.py")):
        if path in PICKLE_ALLOWED:
            continue
        tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
        where = path.relative_to(ROOT)
        for node in ast.walk(tree):
            if isinstance(node, ast.Import | ast.ImportFrom):
                names = [a.name for a in node.names] + ([node.module] if isinstance(node, ast.ImportFrom) else [])
                bad = [n for n in names if n and n.split(".")[0] in ("pickle", "cPickle", "dill", "shelve", "marshal")]
                if bad:
                    problems.append(f"{where}:{node.lineno} imports {bad}")
        for node, obj, attr in _calls(tree):
            if obj == "torch" and attr == "load" and not _is_const(_kw(node, "weights_only"), True):
                problems.append(f"{where}:{node.lineno} torch.load without weights_only=True")
            if obj in ("np", "numpy") and attr == "load" and _is_const(_kw(node, "allow_pickle"), True):
                problems.append(f"{where}:{node.lineno} np.load(allow_pickle=True)")
            if obj in ("pd", "pandas") and attr == "read_pickle":
                problems.append(f"{where}:{node.lineno} pandas.read_pickle")
            if obj == "yaml" and attr in ("load", "unsafe_load", "full_load"):
                problems.append(f"{where}:{node.lineno} yaml.{attr} (use yaml.safe_load)")
            if obj == "joblib" and attr == "load":
                problems.append(f"{where}:{node.lineno} joblib.load")
    assert not problems, "\n".join(problems)


def test_the_pickle_importer_refuses_to_unpickle_unless_asked():
    text = (PACKAGE / "datasets" / "import_pickle.py").read_text(encoding="utf-8")
    assert "allow_pickle" in text and "find_class" in text  # an explicit opt-in and a restricted unpickler


def test_nothing_binds_a_wildcard_address_in_the_package():
    problems = []
    for path in sorted(PACKAGE.rglob("*.py")):
        text = path.read_text(encoding="utf-8")
        for n, line in enumerate(text.splitlines(), 1):
            if "0.0.0.0" in line or "INADDR_ANY" in line or "'::'" in line or '"::"' in line:
                problems.append(f"{path.relative_to(ROOT)}:{n}: {line.strip()}")
    assert not problems, "\n".join(problems)


def _this_process_and_its_descendants() -> list[int]:
    """This pid and every live descendant's (the rig's reader and fake-device processes), from /proc."""
    parents: dict[int, int] = {}
    for status in Path("/proc").glob("[0-9]*/status"):
        with contextlib.suppress(OSError, ValueError, StopIteration):
            ppid = next(line for line in status.read_text().splitlines() if line.startswith("PPid:"))
            parents[int(status.parent.name)] = int(ppid.split()[1])
    family = [os.getpid()]
    for pid in family:  # grows while it is walked: breadth-first over the process tree
        family.extend(child for child, parent in parents.items() if parent == pid and child not in family)
    return family


def _listening_addresses_of_this_process() -> list[str]:
    """Local addresses of the TCP sockets this process and its descendants listen on (from /proc)."""
    inodes = set()
    for pid in _this_process_and_its_descendants():
        with contextlib.suppress(OSError):
            for fd in Path(f"/proc/{pid}/fd").iterdir():
                with contextlib.suppress(OSError):
                    target = fd.readlink().as_posix()
                    if target.startswith("socket:["):
                        inodes.add(target[8:-1])
    out = []
    for table, family in (("/proc/net/tcp", socket.AF_INET), ("/proc/net/tcp6", socket.AF_INET6)):
        with contextlib.suppress(OSError):
            for line in Path(table).read_text().splitlines()[1:]:
                cols = line.split()
                if cols[3] != "0A" or cols[9] not in inodes:  # 0A = LISTEN
                    continue
                hexaddr = cols[1].split(":")[0]
                raw = bytes.fromhex(hexaddr)
                # /proc prints each 32-bit word in host (little-endian) order.
                raw = b"".join(raw[i : i + 4][::-1] for i in range(0, len(raw), 4))
                out.append(socket.inet_ntop(family, raw))
    return out


@pytest.mark.skipif(not Path("/proc/self/fd").exists(), reason="needs /proc")
def test_a_running_fake_rig_listens_on_loopback_only():
    from tasa_data.recorders.rig import Rig
    from tasa_data.recorders.rig_config import RigConfig

    before = set(_listening_addresses_of_this_process())
    rig = Rig(RigConfig().with_backend("fake"))
    with rig:
        addrs = _listening_addresses_of_this_process()
        assert rig.fakes["xela"].url.startswith("ws://127.0.0.1:")
    new = [a for a in addrs if a not in before] or addrs
    assert new, "the fake XELA server should be listening"
    assert all(a in ("127.0.0.1", "::1") for a in addrs), addrs


# ----- writes stay inside the dataset root -----
@settings(max_examples=200, deadline=None)
@given(st.integers(0, 10**12))
def test_episode_file_paths_stay_inside_the_root(tmp_path_factory, index):
    from tasa_data.datasets import journal

    root = tmp_path_factory.getbasetemp() / "ds"
    for p in (sidecar.ground_truth_path(root, index), journal.journal_path(root, index)):
        assert is_within(root, p)


def _frames(n: int, task_string: str) -> dict:
    profile = DEFAULT_PROFILE
    rng = np.random.default_rng(0)
    tick = 10**12 + np.arange(n, dtype=np.int64) * 10**8
    f = {
        "observation.state": rng.normal(size=(n, profile.n_joints)).astype(np.float32),
        "observation.tactile": rng.normal(size=(n, profile.n_tactile)).astype(np.float32),
        "action": rng.normal(size=(n, profile.n_joints)).astype(np.float32),
        "task": task_string,
    }
    for s in TIMING_STREAMS:
        f[timing_key(s)] = tick.reshape(n, 1)
    return f


def test_hostile_names_in_records_and_ids_write_nothing_outside_the_root(tmp_path):
    from tasa_data.datasets.tasks import get_task
    from tasa_data.datasets.writer import DatasetWriter

    base = tmp_path / "area"
    base.mkdir()
    root = base / "ds"
    before = snapshot(base)
    task = get_task("self_touch")
    w = DatasetWriter(root, "self_touch", repo_id="../../../../tmp/escape", rig="sim").open()
    try:
        rec = sidecar.EpisodeRecord(
            episode_index=999999,  # the writer numbers episodes itself
            task="self_touch",
            calibration_id="../../../calib",
            extra={"path": "../../outside", "/abs": "/etc/passwd"},
        )
        gt = {"../../gt_escape": np.zeros(3), "/abs/gt": np.ones(3)}
        idx = w.write_episode(_frames(5, task.task_string({})), rec, ground_truth=gt)
    finally:
        w.close()
    assert idx == 0
    assert written_outside(base, before, root) == []
    assert not (tmp_path / "escape").exists()


@pytest.mark.parametrize("task", ["../../evil", "/etc/passwd", "self_touch/../../x"])
def test_a_task_name_cannot_name_a_path(tmp_path, task):
    from tasa_data.datasets.writer import DatasetWriter

    before = snapshot(tmp_path)
    with pytest.raises((ValueError, KeyError, RuntimeError)):
        DatasetWriter(tmp_path / "ds", task).open()
    assert written_outside(tmp_path, before, tmp_path / "ds") == []


# ----- the XELA client bounds message sizes -----
class _OversizeServer:
    """A loopback websocket server: valid frames, one oversized message on the first connection, then frames."""

    def __init__(self, big_bytes: int) -> None:
        from websockets.sync.server import serve

        from tasa_data.drivers.xela.fake import FakeXelaServer

        self._frames = FakeXelaServer()
        self._big = "x" * big_bytes
        self._connections = 0
        self._stop = threading.Event()
        self.server = serve(self._handle, "127.0.0.1", 0, compression=None, max_size=None)
        self.thread = threading.Thread(target=self.server.serve_forever, name="xela-oversize", daemon=True)
        self.thread.start()

    @property
    def url(self) -> str:
        host, port = self.server.socket.getsockname()[:2]
        return f"ws://{host}:{port}"

    def _handle(self, ws) -> None:
        self._connections += 1
        first = self._connections == 1
        counter = 0
        with contextlib.suppress(Exception):
            while not self._stop.is_set():
                counter += 1
                ws.send(self._frames.build_frame(counter, time.monotonic()))
                if first and counter == 20:
                    ws.send(self._big)
                time.sleep(0.01)

    def close(self) -> None:
        self._stop.set()
        self.server.shutdown()
        self.thread.join(5)


def test_xela_client_refuses_an_oversized_message_and_keeps_streaming():
    from tasa_data.drivers.xela.driver import XelaConfig, XelaStream

    server = _OversizeServer(big_bytes=256 * 1024)
    stream = XelaStream(XelaConfig(url=server.url, max_message_bytes=64 * 1024, reconnect_min_s=0.05))
    try:
        stream.connect()
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline:
            h = stream.health()
            if h["rejected"]["too_large"] >= 1 and h["frames_received"] > 40:
                break
            time.sleep(0.05)
        h = stream.health()
        assert h["rejected"]["too_large"] >= 1, h
        assert h["reconnects"] == 0, h  # skipped unparsed (under 8 x max_message_bytes): the connection kept
        assert h["frames_received"] > 40, h  # frames keep coming after the refused message
        assert stream.error() is None
    finally:
        stream.disconnect()
        server.close()


def test_fake_and_sim_rigs_get_the_documented_watchdog():
    """docs/simulation.md, docs/lerobot.md: the fake and simulated hands' PD watchdog is 1 s (a real one 15 ms)."""
    from tasa_data.recorders.builtin_backends import FAKE_ALLEGRO_WATCHDOG_S
    from tasa_data.recorders.rig import Rig
    from tasa_data.recorders.rig_config import RigConfig

    assert FAKE_ALLEGRO_WATCHDOG_S == 1.0
    with Rig(RigConfig().with_backend("fake")) as rig:
        assert rig.hand.config.watchdog_s == pytest.approx(1.0)
    if sys.modules.get("mujoco") is not None or _importable("mujoco"):
        from tasa_data.sim.rig import _SIM_WATCHDOG_S

        assert _SIM_WATCHDOG_S == 1.0


def _importable(name: str) -> bool:
    import importlib.util

    return importlib.util.find_spec(name) is not None


# ----- ordinary mistakes: one line on stderr, exit 2, naming what to check (docs/reliability.md) -----
def _one_line_error(capsys, rc: int, prog: str, *needles: str) -> str:
    err = capsys.readouterr().err
    assert rc == 2, f"exit {rc}, stderr:\n{err}"
    assert "Traceback" not in err, err
    errors = [line for line in err.splitlines() if line.startswith(f"{prog}: error:")]
    assert len(errors) == 1, err
    for needle in needles:
        assert needle in errors[0], errors[0]
    return errors[0]


@pytest.fixture(scope="module")
def small_dataset(tmp_path_factory) -> Path:
    from dataset_factory import Spec, make_dataset

    root = tmp_path_factory.mktemp("bad_input") / "pencil"
    make_dataset(root, "pencil", [Spec({"diameter": 0.7, "angle": -20}, source_id=1, length=4)] * 2)
    return root


@contextlib.contextmanager
def _read_only(folder: Path):
    """`folder` made read-only for this process: a read-only bind mount as root (chmod does not stop root), else
    chmod. Skips where neither is possible."""
    import os
    import shutil
    import stat
    import subprocess

    if os.geteuid() != 0:
        modes = {p: p.stat().st_mode for p in [folder, *folder.rglob("*")]}
        for p in modes:
            p.chmod(stat.S_IMODE(modes[p]) & ~0o222)
        try:
            yield folder
        finally:
            for p, mode in modes.items():
                p.chmod(stat.S_IMODE(mode))
        return
    mount = shutil.which("mount")
    target = folder.with_name(folder.name + "_ro")
    target.mkdir()
    ok = mount and subprocess.run([mount, "--bind", str(folder), str(target)], capture_output=True).returncode == 0
    if not ok:
        target.rmdir()
        pytest.skip("no read-only bind mount here (needs CAP_SYS_ADMIN)")
    try:
        if subprocess.run([mount, "-o", "remount,bind,ro", str(target)], capture_output=True).returncode != 0:
            pytest.skip("cannot remount the bind mount read-only")
        yield target
    finally:
        subprocess.run(["umount", str(target)], capture_output=True)
        with contextlib.suppress(OSError):
            target.rmdir()


def test_tasa_record_root_that_is_a_file(tmp_path, capsys):
    from tasa_data.recorders.record_cli import main

    a_file = tmp_path / "notes.txt"
    a_file.write_text("x")
    args = ["--rig=fake", "--headless=true", "--episode_s=0.3"]
    _one_line_error(capsys, main([*args, f"--root={a_file}"]), "tasa-record", str(a_file), "is a file")
    _one_line_error(capsys, main([*args, f"--root={a_file}/ds"]), "tasa-record", str(a_file), "is a file")
    assert a_file.read_text() == "x"


def test_read_only_root_refuses_writes_in_one_line_and_reads_work(small_dataset, tmp_path, capsys):
    import shutil

    from tasa_data.datasets.cli import main
    from tasa_data.recorders.record_cli import main as record

    src = tmp_path / "pencil"
    shutil.copytree(small_dataset, src)
    with _read_only(src) as root:
        with pytest.raises(OSError):
            (root / "probe").write_text("x")
        for argv in (
            ["delete-episodes", f"--root={root}", "--episodes=[0]"],
            ["relabel", f"--root={root}", "--episodes=[0]", "--set_outcome=success"],
            ["relabel", f"--root={root}", "--episodes=[0]", "--set_condition.angle=0"],
            ["repair", f"--root={root}"],
        ):
            line = _one_line_error(capsys, main(argv), f"tasa-dataset {argv[0]}", str(root))
            assert "read-only" in line or "permission denied" in line, line
        rc = record(["--rig=fake", "--task=pencil", "--condition.diameter=0.7", "--condition.angle=-20",
                     f"--root={root}", "--headless=true", "--episode_s=0.3"])  # fmt: skip
        line = _one_line_error(capsys, rc, "tasa-record", str(root))
        assert "read-only" in line or "permission denied" in line, line
        # reading commands work where the dataset is
        assert main(["info", f"--root={root}"]) == 0
        assert main(["check", f"--root={root}"]) == 0
        assert main(["coverage", f"--root={root}"]) == 0
        assert main(["export", f"--root={root}", f"--output={tmp_path / 'x.npz'}"]) == 0
        assert (tmp_path / "x.npz").is_file()
        assert "Traceback" not in capsys.readouterr().err


@pytest.mark.parametrize("command", ["select", "filter", "delete-episodes"])
def test_unknown_task_in_a_query(small_dataset, tmp_path, capsys, command):
    from tasa_data.datasets.cli import main

    argv = [command, f"--root={small_dataset}", "--task=foo"]
    if command != "delete-episodes":
        argv.append(f"--output_root={tmp_path / 'out'}")
    line = _one_line_error(capsys, main(argv), f"tasa-dataset {command}", "unknown task 'foo'; known: ")
    assert "self_touch" in line and "pencil" in line
    assert not (tmp_path / "out").exists()


def test_check_and_repair_on_an_empty_dataset(tmp_path, capsys):
    from tasa_data.datasets.check import check_dataset
    from tasa_data.datasets.cli import main
    from tasa_data.datasets.writer import DatasetWriter

    root = tmp_path / "empty"
    DatasetWriter(root, "pencil").open().close()
    capsys.readouterr()
    line = _one_line_error(capsys, main(["check", f"--root={root}"]), "tasa-dataset check", "has no episodes")
    assert "tasa-dataset repair" not in line and "Offline" not in line
    (problem,) = check_dataset(root).problems
    assert "has no episodes" in problem
    assert main(["repair", f"--root={root}"]) == 0
    assert "has no episodes" in capsys.readouterr().out
