"""The fuzzed parsers: every place tasa-data reads bytes or text it did not write itself, with valid seeds.

Each `Target` turns one input (bytes) into an outcome label: "accepted" (possibly with a kind) or
"rejected:<reason>", the reason being the parser's own typed error or counter. Raising anything else is an
unhandled exception, which the fuzzer counts as a failure, and so is a broken property (a packet that
does not round-trip, a tactile frame of the wrong shape, a PWM beyond its cap). Targets:

- dynamixel_status: Sync Read replies through the leader driver's real decode path (dynamixel-sdk's
  PacketHandler/GroupSyncRead under `DynamixelLeader.read_once`), the reply bytes fuzzed;
- dynamixel_packets: the Protocol 2.0 incremental parser (`dynamixel_protocol.PacketParser`), fed in
  random chunks, every packet it returns re-encoded and re-parsed;
- dynamixel_fake: the fake servo chain's instruction parser and handler (what the fake servos hear);
- allegro_frames: CAN frames from the hand through the `allegro_protocol` decoders, dispatched on id;
- allegro_fake_rx: host frames through the simulated hand's receive path (what the fake hand obeys);
- xela_frames: XELA server messages through `xela_protocol.parse_frame` (both layouts, raw/calibrated);
- rig_config: rig/record config files (YAML or JSON) through draccus into `RecordConfig` and its checks;
- sidecar: `meta/tasa/episodes.jsonl` and `dataset.json` read back through `sidecar.read_*`.
"""

from __future__ import annotations

import io
import json
import math
import random
import struct
import tempfile
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from reliability.mutate import JSON_TOKENS, mutate_bytes, mutate_json_text
from tasa_data.hand import DEFAULT_PROFILE, HandProfile

Mutator = Callable[[random.Random, bytes, list[bytes]], bytes]


class PropertyViolationError(AssertionError):
    """A parser accepted an input but what it returned breaks a documented property."""


@dataclass
class Target:
    """One fuzzed parser: seeds, a mutator and `run(input) -> outcome label`; `close()` frees its resources."""

    name: str
    seeds: list[bytes]
    run: Callable[[bytes], str]
    mutate: Mutator
    close: Callable[[], None] = lambda: None
    stats: Callable[[], dict] = dict
    expected: tuple[type[BaseException], ...] = field(default=())


def _byte_mutator(tokens: tuple[bytes, ...] = ()) -> Mutator:
    def m(rng: random.Random, data: bytes, seeds: list[bytes]) -> bytes:
        return mutate_bytes(rng, data, seeds, tokens)

    return m


def _prefixed(inner: Mutator, n: int = 1) -> Mutator:
    """Mutate everything after an n-byte selector prefix (the prefix picks the parser variant)."""

    def m(rng: random.Random, data: bytes, seeds: list[bytes]) -> bytes:
        return data[:n] + inner(rng, data[n:], [s[n:] for s in seeds])

    return m


# ----------------------------------------------------------------------------------------------------------
# Dynamixel
# ----------------------------------------------------------------------------------------------------------
class ReplySerial:
    """A serial line that answers each written instruction with the reply under test (all bytes at once)."""

    def __init__(self) -> None:
        self.reply = b""
        self.is_open = True
        self.baudrate = 57600
        self.timeout = 0.0
        self._buf = bytearray()

    def write(self, data: bytes) -> int:
        self._buf += self.reply
        return len(data)

    def read(self, size: int = 1) -> bytes:
        out = bytes(self._buf[:size])
        del self._buf[:size]
        return out

    @property
    def in_waiting(self) -> int:
        return len(self._buf)

    def reset_input_buffer(self) -> None:
        self._buf.clear()

    def close(self) -> None:
        self.is_open = False


def _position_bytes(counts: int) -> bytes:
    from tasa_data.drivers.dynamixel import protocol as dxp

    return dxp.to_int32(counts).to_bytes(4, "little", signed=True)


class LeaderReplyHarness:
    """A connected `DynamixelLeader` whose Sync Read replies are whatever bytes the caller gives.

    The leader connects to a fake chain (pings, configuration), then the harness swaps the SDK port's
    serial line for a `ReplySerial`; `read(reply)` is one `read_once()` through dynamixel-sdk's
    GroupSyncRead and the driver's decoding. All reply bytes are available at once, so the SDK's packet
    timeout is answered "expired" as soon as it asks: a packet still short then never completes.
    """

    def __init__(self, profile: HandProfile = DEFAULT_PROFILE) -> None:
        from tasa_data.drivers.dynamixel.driver import DynamixelLeader, DynamixelLeaderConfig
        from tasa_data.drivers.dynamixel.fake import FakeDynamixelChain

        cfg = DynamixelLeaderConfig(
            port="fuzz", read_hz=0, max_consecutive_failures=10**9, max_stale_s=1e9, latency_timer_ms=1.0
        )
        self.ids = cfg.resolved_ids(profile)
        self.leader = DynamixelLeader(
            cfg, serial=FakeDynamixelChain(self.ids, realtime=False).serial(), profile=profile
        )
        self.leader.connect(start_reader=False)
        self.line = ReplySerial()
        port = self.leader._port
        port.ser = self.line
        port.isPacketTimeout = lambda: True

    def failures_by_kind(self) -> dict[str, int]:
        return dict(self.leader._failures_by_kind)

    def read(self, reply: bytes):
        """The LeaderSample decoded from `reply`, or None (a counted failure)."""
        self.line.reply = reply
        return self.leader.read_once()

    def close(self) -> None:
        self.leader.disconnect()


def dynamixel_status_target(profile: HandProfile = DEFAULT_PROFILE, seed: int = 0) -> Target:
    """Sync Read replies into the leader driver, through dynamixel-sdk, as `read_once()` sees them."""
    from tasa_data.drivers.dynamixel import protocol as dxp

    h = LeaderReplyHarness(profile)
    ids = h.ids
    rng = random.Random(seed)
    seeds = []
    for _ in range(6):
        seeds.append(b"".join(dxp.build_status(i, 0, _position_bytes(rng.randrange(-(2**31), 2**31))) for i in ids))
    stuffed = dxp.build_status(ids[0], 0, b"\xff\xff\xfd\x00")  # a position that needs byte stuffing
    seeds.append(stuffed + b"".join(dxp.build_status(i, 0, _position_bytes(2048)) for i in ids[1:]))
    seeds.append(b"".join(dxp.build_status(i, dxp.ERR_ALERT_BIT, _position_bytes(0)) for i in ids))
    seeds.append(b"\x00\xff\xff" + seeds[0])

    def run(data: bytes) -> str:
        before = h.failures_by_kind()
        sample = h.read(data)
        if sample is None:
            after = h.failures_by_kind()
            kinds = [k for k in after if after[k] != before.get(k, 0)]
            return "rejected:" + (kinds[0] if kinds else "unknown")
        if sample.counts.shape != (len(ids),):
            raise PropertyViolationError(f"sample has {sample.counts.shape} counts for {len(ids)} servos")
        return "accepted"

    tokens = (b"\xff\xff\xfd\x00", b"\x55", b"\xff\xff\xfd\xfd", bytes([ids[0]]))
    return Target("dynamixel_status", seeds, run, _byte_mutator(tokens), h.close)


def dynamixel_packets_target(seed: int = 0) -> Target:
    """The incremental Protocol 2.0 parser, fed in random chunks; every packet out must round-trip."""
    from tasa_data.drivers.dynamixel import protocol as dxp

    rng = random.Random(seed)
    seeds = [
        dxp.build_status(1, 0, _position_bytes(1234)),
        dxp.build_status(3, dxp.ERR_CRC),
        dxp.sync_read_request(dxp.ADDR_PRESENT_POSITION, 4, list(range(1, 9))),
        dxp.build_packet(1, dxp.INST_WRITE, bytes([dxp.ADDR_TORQUE_ENABLE, 0, 1])),
        dxp.build_packet(dxp.BROADCAST_ID, dxp.INST_PING),
        dxp.build_status(2, 0, b"\xff\xff\xfd\xff\xff\xfd"),
        b"\xff\xff\xfd" + dxp.build_status(4, 0, b"\x00" * 4),
    ]

    def run(data: bytes) -> str:
        parser = dxp.PacketParser()
        packets = []
        i = 0
        while i < len(data):
            j = i + rng.choice((1, 2, 7, 11, 64, len(data)))
            packets += parser.feed(data[i:j])
            i = j
        for p in packets:
            again = dxp.PacketParser().feed(dxp.build_packet(p.id, p.instruction, p.params))
            if len(again) != 1 or again[0] != p:
                raise PropertyViolationError(f"packet {p} does not round-trip through build_packet")
        if packets:
            return "accepted"
        if parser.crc_errors:
            return "rejected:crc"
        if parser.bad_length:
            return "rejected:bad_length"
        if parser.pending():
            return "rejected:incomplete"
        return "rejected:no_header"

    tokens = (dxp.HEADER, b"\xff\xff\xfd", b"\xfd", b"\x55")
    return Target("dynamixel_packets", seeds, run, _byte_mutator(tokens))


def dynamixel_fake_target(profile: HandProfile = DEFAULT_PROFILE) -> Target:
    """Instructions into the fake servo chain (parser + handler); a fresh chain every 500 inputs."""
    from tasa_data.drivers.dynamixel import protocol as dxp
    from tasa_data.drivers.dynamixel.fake import FakeDynamixelChain

    ids = tuple(range(1, profile.n_joints + 1))
    seeds = [
        dxp.build_packet(dxp.BROADCAST_ID, dxp.INST_PING),
        dxp.build_packet(1, dxp.INST_PING),
        dxp.sync_read_request(dxp.ADDR_PRESENT_POSITION, 4, list(ids)),
        dxp.build_packet(2, dxp.INST_READ, (dxp.ADDR_MODEL_NUMBER).to_bytes(2, "little") + (2).to_bytes(2, "little")),
        dxp.build_packet(1, dxp.INST_WRITE, dxp.ADDR_RETURN_DELAY_TIME.to_bytes(2, "little") + b"\x00"),
        dxp.build_packet(
            dxp.BROADCAST_ID,
            dxp.INST_SYNC_WRITE,
            dxp.ADDR_GOAL_POSITION.to_bytes(2, "little") + (4).to_bytes(2, "little") + b"\x01" + _position_bytes(7),
        ),
    ]
    state = {"chain": None, "n": 0}

    def chain():
        if state["chain"] is None or state["n"] >= 500:
            state["chain"], state["n"] = FakeDynamixelChain(ids, realtime=False), 0
        state["n"] += 1
        return state["chain"]

    def run(data: bytes) -> str:
        c = chain()
        p = c.parser
        before = (sum(c.instructions.values()), p.crc_errors, p.bad_length)
        ser = c.serial()
        ser.write(data)
        answered = ser.in_waiting
        ser.reset_input_buffer()
        if sum(c.instructions.values()) > before[0]:
            return "accepted" if answered else "accepted:silent"
        if p.crc_errors > before[1]:
            return "rejected:crc"
        if p.bad_length > before[2]:
            return "rejected:bad_length"
        return "rejected:ignored"

    tokens = (dxp.HEADER, b"\xff\xff\xfd", b"\xfe", b"\x82", b"\x83")
    return Target("dynamixel_fake", seeds, run, _byte_mutator(tokens))


# ----------------------------------------------------------------------------------------------------------
# Allegro CAN
# ----------------------------------------------------------------------------------------------------------
def encode_can_input(msg) -> bytes:
    """A CAN frame as fuzz input: flags (extended, remote, error), 4-byte id, dlc, data."""
    flags = int(msg.is_extended_id) | int(msg.is_remote_frame) << 1 | int(msg.is_error_frame) << 2
    return bytes([flags]) + struct.pack("<I", msg.arbitration_id) + bytes([msg.dlc]) + bytes(msg.data)


def decode_can_input(data: bytes):
    """The CAN frame a fuzz input stands for (a frame python-can could deliver: classic or FD length)."""
    import can

    data = data.ljust(6, b"\x00")
    flags = data[0]
    extended = bool(flags & 1)
    aid = struct.unpack("<I", data[1:5])[0] & (0x1FFFFFFF if extended else 0x7FF)
    payload = data[6 : 6 + 64]
    remote = bool(flags & 2)
    fd = len(payload) > 8
    return can.Message(
        arbitration_id=aid,
        is_extended_id=extended,
        is_remote_frame=remote and not fd,
        is_error_frame=bool(flags & 4),
        is_fd=fd,
        dlc=min(data[5], 15) if remote and not fd else None,
        data=None if remote and not fd else payload,
        check=False,
    )


def decode_hand_frame(msg, device_id: int = 0) -> str:
    """What the driver makes of one frame from the hand (its id dispatch, with the protocol's decoders)."""
    from tasa_data.drivers.allegro import protocol as proto

    if msg.is_error_frame:
        return "rejected:error_frame"
    msg_id, dev = proto.split_wire_id(msg.arbitration_id)
    if msg.is_extended_id:
        return "rejected:extended_id"
    if dev != device_id:
        return "rejected:other_device"
    if msg.is_remote_frame:
        return "rejected:remote"
    data = bytes(msg.data)
    if msg_id in proto.FINGER_POSE_IDS:
        q = proto.decode_finger_pose(data)
        if len(q) != proto.JOINTS_PER_FINGER or not all(math.isfinite(x) and abs(x) < 3.0 for x in q):
            raise PropertyViolationError(f"FINGER_POSE decoded to {q}")
        return "accepted:pose"
    if msg_id == proto.HAND_INFO:
        proto.check_hw_version(proto.decode_hand_info(data))
        return "accepted:hand_info"
    if msg_id == proto.SERIAL:
        s = proto.decode_serial(data)
        if not isinstance(s, str) or len(s) > proto.SERIAL_DLC:
            raise PropertyViolationError(f"serial {s!r}")
        return "accepted:serial"
    if msg_id in proto.SET_TORQUE_IDS:  # the hand never sends these; decode as the simulated hand does
        proto.decode_torques(data)
        return "accepted:torque"
    if msg_id == proto.SET_PERIOD:
        proto.decode_period(data)
        return "accepted:period"
    return "rejected:unknown_id"


def _allegro_seeds() -> list[bytes]:
    from tasa_data.drivers.allegro import protocol as proto

    msgs = [proto.frame(proto.FINGER_POSE + f, proto.encode_finger_pose((0.1 * f, -0.2, 0.5, 1.0))) for f in range(4)]
    msgs += [
        proto.frame(proto.HAND_INFO, proto.encode_hand_info(proto.HandInfo(0x0400, 1, 1, 30, 1))),
        proto.frame(proto.SERIAL, proto.encode_serial("SAH04012")),
        proto.frame(proto.SET_TORQUE, proto.encode_torques((100, -100, 0, 5))),
        proto.frame(proto.SET_PERIOD, proto.encode_period(3)),
        proto.frame(proto.HAND_INFO, remote=True),
        proto.frame(proto.SYSTEM_ON),
        proto.frame(proto.SYSTEM_OFF),
    ]
    return [encode_can_input(m) for m in msgs]


def allegro_frames_target() -> Target:
    """Frames from the hand through the protocol decoders."""
    from tasa_data.drivers.allegro.protocol import AllegroFrameError, UnsupportedHardwareError

    def run(data: bytes) -> str:
        msg = decode_can_input(data)
        try:
            return decode_hand_frame(msg)
        except UnsupportedHardwareError:
            return "rejected:hw_version"
        except AllegroFrameError:
            return "rejected:frame_length"

    return Target("allegro_frames", _allegro_seeds(), run, _byte_mutator((b"\x00\x00\x00\x00", b"\x08")))


def allegro_fake_rx_target(profile: HandProfile = DEFAULT_PROFILE) -> Target:
    """Host frames into the simulated hand's receive path (not started: nothing is sent back)."""
    import time

    from tasa_data.drivers.allegro.fake import SimulatedAllegro
    from tasa_data.hand import PWM_GLOBAL_MAX

    sim = SimulatedAllegro("fuzz-unused", interface="virtual", profile=profile, answer_rtr=False)
    count = {"n": 0}

    def run(data: bytes) -> str:
        msg = decode_can_input(data)
        sim._handle(msg, time.monotonic())  # the fake's own receive path, as its thread calls it
        count["n"] += 1
        if count["n"] % 1000 == 0:
            sim.clear_received()
        pwm = sim.pwm
        if not np.all(np.abs(pwm) <= PWM_GLOBAL_MAX):
            raise PropertyViolationError(f"simulated hand applies PWM {pwm.max()} beyond {PWM_GLOBAL_MAX}")
        return "handled"

    return Target("allegro_fake_rx", _allegro_seeds(), run, _byte_mutator((b"\x00\x00\x00\x00", b"\x08")))


# ----------------------------------------------------------------------------------------------------------
# XELA
# ----------------------------------------------------------------------------------------------------------
_XELA_VARIANTS = {ord("P"): ("per_tip", False), ord("C"): ("per_tip", True), ord("A"): ("allegro_set", False)}


def xela_seeds(profile: HandProfile = DEFAULT_PROFILE) -> list[bytes]:
    """Frames as the fake server sends them (each fault kind too), prefixed with the layout selector."""
    from tasa_data.drivers.xela.fake import FakeXelaServer

    out = []
    for sel, (layout, calibrated) in _XELA_VARIANTS.items():
        server = FakeXelaServer(layout=layout, profile=profile, calibrated=calibrated, seed=sel)
        for k, fault in enumerate((None, None, "wrong_count", "dropout", "malformed")):
            out.append(bytes([sel]) + server.build_frame(k, 0.01 * k, fault).encode())
        out.append(bytes([sel]) + b'{"message":"Welcome"}')
    # Hex-only and integer-only sensors.
    hexonly = FakeXelaServer(profile=profile, include_integer=False)
    out.append(b"P" + hexonly.build_frame(9, 0.1).encode())
    intonly = FakeXelaServer(profile=profile, include_data=False)
    out.append(b"P" + intonly.build_frame(10, 0.1).encode())
    return out


def xela_frames_target(profile: HandProfile = DEFAULT_PROFILE) -> Target:
    from tasa_data.drivers.xela.protocol import COUNT_MAX, XelaFrameError, parse_frame
    from tasa_data.drivers.xela.taxel_map import resolve_fingertip_map

    maps = {layout: resolve_fingertip_map(layout, profile) for layout, _ in _XELA_VARIANTS.values()}
    shape = profile.tactile_shape

    def run(data: bytes) -> str:
        layout, calibrated = _XELA_VARIANTS.get(data[0] if data else 0, ("per_tip", False))
        body = data[1:]
        # Websockets deliver text frames as str and binary frames as bytes: both reach the parser.
        message: str | bytes = body.decode("utf-8", "replace") if len(body) % 2 else body
        try:
            frame = parse_frame(message, maps[layout], profile, use_calibrated=calibrated)
        except XelaFrameError as e:
            return f"rejected:{e.reason}"
        if frame is None:
            return "accepted:control"
        raw = frame.raw
        if raw.shape != shape or raw.dtype != np.float32 or not np.all(np.isfinite(raw)):
            raise PropertyViolationError(f"frame raw {raw.shape} {raw.dtype} (expected {shape} float32, finite)")
        if frame.source != "calibrated" and (raw.min() < 0 or raw.max() > COUNT_MAX):
            raise PropertyViolationError(f"counts outside 0..{COUNT_MAX}")
        if not (isinstance(frame.counter, int) and frame.counter >= 0):
            raise PropertyViolationError(f"counter {frame.counter!r}")
        return "accepted"

    keys = ("message", "time", "integer", "data", "calibrated", "taxels", "sensors", "1", "2", "3")

    def mutate(rng: random.Random, data: bytes, seeds: list[bytes]) -> bytes:
        sel, body = data[:1], data[1:]
        if rng.random() < 0.5:
            return sel + mutate_json_text(rng, body, keys)
        return sel + mutate_bytes(rng, body, [s[1:] for s in seeds], JSON_TOKENS)

    return Target("xela_frames", xela_seeds(profile), run, mutate)


# ----------------------------------------------------------------------------------------------------------
# Rig config files
# ----------------------------------------------------------------------------------------------------------
RIG_YAML_SEEDS = (
    b"""rig: real
task: self_touch
root: data/self_touch
episodes: 20
devices:
  leader:
    backend: real
    config:
      port: /dev/serial/by-id/usb-FTDI_USB__-__Serial_Converter-if00-port0
      baudrate: 1000000
      ids: [1, 2, 3, 4, 5, 6, 7, 8]
      calibration_path: calib/leader.json
      latency_timer_ms: 1
  allegro:
    backend: real
    config:
      interface: socketcan
      channel: can0
      device_id: 0
      handedness: left
  xela:
    backend: real
    config:
      url: ws://127.0.0.1:5000
      fingertip_map: per_tip
      baseline_s: 1.0
bounds:
  follower: 0.05
  tactile: 0.1
""",
    b"""task: pencil
condition:
  diameter: 0.7
  angle: -20
rig: sim
devices:
  xela:
    config:
      fingertip_map: {index_tip: {sensor: "1", taxels: [0, 1, 2]}}
""",
    b"rig: fake\nepisodes: 2\nfps: 10\nepisode_s: 0.5\nheadless: true\n",
)


def rig_config_seeds() -> list[bytes]:
    import yaml

    out = [b"Y" + s for s in RIG_YAML_SEEDS]
    for s in RIG_YAML_SEEDS:
        out.append(b"J" + json.dumps(yaml.safe_load(s)).encode())
    return out


def rig_config_target(full_parse_every: int = 200) -> Target:
    """Config files through draccus into RecordConfig, then the recorder's own checks (`_plan`).

    Expected errors are those `tasa_data.cli.run_main` turns into a one-line exit (ValueError, TypeError,
    draccus errors, CliError); anything else would reach the user as a traceback. Most inputs go through
    draccus's file loader and decoder directly (the argparse layer costs ~40 ms per call); one in
    `full_parse_every` goes through the CLI's own `parse_config` with a real file, the same path `tasa-record
    --config_path` takes.
    """
    import mergedeep
    from draccus import cfgparsing
    from draccus.parsers import decoding
    from draccus.utils import DraccusException

    from tasa_data.cli import CliError, parse_config
    from tasa_data.recorders.record_cli import RecordConfig, _plan

    tmp = tempfile.TemporaryDirectory(prefix="tasa-fuzz-rig-")
    count = {"n": 0}

    def run(data: bytes) -> str:
        kind = "json" if data[:1] == b"J" else "yaml"
        text = data[1:].decode("utf-8", "replace")
        count["n"] += 1
        try:
            if full_parse_every and count["n"] % full_parse_every == 0:
                path = Path(tmp.name) / f"rig.{kind}"
                path.write_text(text, encoding="utf-8")
                cfg = parse_config(RecordConfig, ["--config_path", str(path)], "tasa-record", ("condition",))
            else:
                d = cfgparsing.load_config(io.StringIO(text), file=f"rig.{kind}")
                cfg = decoding.decode(RecordConfig, mergedeep.merge(d, {}))
            _plan(cfg)
        except DraccusException as e:
            return f"rejected:{type(e).__name__}"
        except CliError:
            return "rejected:CliError"
        except (ValueError, TypeError) as e:
            return f"rejected:{type(e).__name__}"
        except AttributeError:
            # draccus' decoder on a file of the wrong shape; tasa_data.cli.parse_config turns it into a CliError
            return "rejected:AttributeError"
        return "accepted"

    yaml_tokens = (
        b": ",
        b"\n  ",
        b"- ",
        b"{",
        b"[",
        b"~",
        b"null",
        b".inf",
        b"0x1F",
        b"&a ",
        b"*a",
        b"!!python/name:os.system",
        b"!!python/object/apply:os.system [echo]",
        b"!!binary",
        b"'",
        b'"',
        b"\t",
        b"<<: ",
    )
    fields = ("devices", "leader", "allegro", "xela", "config", "backend", "bounds", "condition", "fps", "rig")

    def mutate(rng: random.Random, data: bytes, seeds: list[bytes]) -> bytes:
        sel, body = data[:1], data[1:]
        if sel == b"J" and rng.random() < 0.6:
            return sel + mutate_json_text(rng, body, fields)
        return sel + mutate_bytes(rng, body, [s[1:] for s in seeds], yaml_tokens + JSON_TOKENS, max_len=1 << 16)

    return Target("rig_config", rig_config_seeds(), run, mutate, tmp.cleanup)


# ----------------------------------------------------------------------------------------------------------
# Sidecar
# ----------------------------------------------------------------------------------------------------------
def sidecar_seeds(profile: HandProfile = DEFAULT_PROFILE) -> list[bytes]:
    from tasa_data.datasets.sidecar import EpisodeRecord

    rng = np.random.default_rng(0)
    recs = []
    for i in range(3):
        recs.append(
            EpisodeRecord(
                episode_index=i,
                task="pencil",
                condition={"diameter": 0.7, "angle": -20},
                split="train" if i < 2 else "test",
                outcome=("unlabelled", "success", "failure")[i],
                rig="sim",
                length=200,
                recorded_at="2025-01-01T00:00:00+00:00",
                calibration_id="cal-1",
                sync={"ticks": 200, "late_ticks": 1, "stale": {"tactile": 0}},
                baseline=[float(x) for x in rng.uniform(0, 40000, size=min(profile.n_tactile, 12))],
                extra={"attempt": i, "seed": i},
            ).to_json()
        )
    lines = [r.encode() for r in recs]
    out = [b"E" + b"\n".join(lines) + b"\n", b"E" + lines[0] + b"\n", b"E" + lines[1][: len(lines[1]) // 2]]
    out.append(b"D" + json.dumps({"format_version": 1, "rig": "sim", "profile": {"handedness": "left"}}).encode())
    return out


def sidecar_target() -> Target:
    """Sidecar files read back as the writer, `tasa-dataset check` and the loaders read them."""
    from tasa_data.datasets import sidecar

    tmp = tempfile.TemporaryDirectory(prefix="tasa-fuzz-sidecar-")
    root = Path(tmp.name)
    (root / sidecar.SIDECAR_DIR).mkdir(parents=True)
    episodes = sidecar.episodes_path(root)
    info = root / sidecar.DATASET_FILE

    def run(data: bytes) -> str:
        try:
            if data[:1] == b"D":
                info.write_bytes(data[1:])
                obj = sidecar.read_dataset_info(root)
                if not isinstance(obj, dict):
                    raise PropertyViolationError(f"dataset info is a {type(obj).__name__}")
            else:
                episodes.write_bytes(data[1:])
                recs = sidecar.read_episodes(root)
                idx = [r.episode_index for r in recs]
                if idx != sorted(set(idx)):
                    raise PropertyViolationError(f"episode indices {idx} not sorted and unique")
                for r in recs:
                    r.validate()
                    r.to_json()  # a record that was accepted can be written back (finite, JSON-able)
        except sidecar.SidecarError as e:
            return "rejected:" + _sidecar_reason(str(e))
        return "accepted"

    keys = ("episode_index", "task", "condition", "split", "outcome", "rig", "length", "baseline", "sync", "extra")

    def mutate(rng: random.Random, data: bytes, seeds: list[bytes]) -> bytes:
        sel, body = data[:1], data[1:]
        lines = body.split(b"\n")
        r = rng.random()
        if r < 0.45 and lines:
            k = rng.randrange(len(lines))
            lines[k] = mutate_json_text(rng, lines[k], keys)
            return sel + b"\n".join(lines)
        if r < 0.6 and lines:  # line-level edits: duplicate, drop, swap, torn last line
            k = rng.randrange(len(lines))
            op = rng.randrange(4)
            if op == 0:
                lines.insert(k, lines[k])
            elif op == 1:
                del lines[k]
            elif op == 2:
                rng.shuffle(lines)
            else:
                lines[-1] = lines[-1][: rng.randrange(len(lines[-1]) + 1)]
            return sel + b"\n".join(lines)
        return sel + mutate_bytes(rng, body, [s[1:] for s in seeds], JSON_TOKENS)

    return Target("sidecar", sidecar_seeds(), run, mutate, tmp.cleanup)


def _sidecar_reason(message: str) -> str:
    for key, reason in (
        ("not valid JSON", "not_json"),
        ("appears twice", "duplicate"),
        ("unknown episode record keys", "unknown_key"),
        ("needs episode_index", "missing_key"),
        ("must be a JSON object", "not_object"),
        ("must hold a JSON object", "not_object"),
        ("larger than", "too_large"),
    ):
        if key in message:
            return reason
    return "invalid_field"


# name -> factory; each fuzzing process builds its own target.
TARGETS: dict[str, Callable[[], Target]] = {
    "dynamixel_status": dynamixel_status_target,
    "dynamixel_packets": dynamixel_packets_target,
    "dynamixel_fake": dynamixel_fake_target,
    "allegro_frames": allegro_frames_target,
    "allegro_fake_rx": allegro_fake_rx_target,
    "xela_frames": xela_frames_target,
    "rig_config": rig_config_target,
    "sidecar": sidecar_target,
}
