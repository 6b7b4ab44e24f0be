"""tasa-xela: a live check of the XELA fingertips, showing which taxels respond when a tip is pressed.

Captures a baseline with the fingers free, then refreshes per fingertip the taxels with the largest
|delta| from the baseline and a map of the tip's layout. Press each fingertip in turn: the pressed
tip must light up, and no other. `--scan=true` looks at whole sensors instead (every taxel, with the
fingertip it maps to or "-"), which is how to find the right taxels of a single-sensor Allegro set.
`--fake=true` runs against the fake server (a press wanders over the tips); `--duration_s` makes it a
one-shot check that prints one report and exits 0 when frames arrived.

    tasa-xela --xela.url=ws://127.0.0.1:5000 --xela.fingertip_map=allegro_set
"""

from __future__ import annotations

import logging
import math
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import numpy.typing as npt

from tasa_data.cli import CliError, run_main
from tasa_data.drivers.xela.driver import XelaConfig, XelaConnectionError, XelaError, XelaStream
from tasa_data.drivers.xela.taxel_map import PER_TIP, FingertipMap
from tasa_data.hand import AXES, HandProfile, get_profile

log = logging.getLogger(__name__)

_CLEAR = "\x1b[H\x1b[J"


@dataclass
class XelaCheckConfig:
    """Options of `tasa-xela` (the XELA connection itself is under --xela.*)."""

    # The XELA stream: --xela.url, --xela.fingertip_map (preset or mapping), --xela.baseline_s, ...
    xela: XelaConfig = field(default_factory=XelaConfig)
    # Hand profile name ("default": index + thumb; "four_finger").
    profile: str = "default"
    # Run against the fake XELA server on loopback instead of --xela.url.
    fake: bool = False
    # Fake server layout (a preset of taxel_map.PRESETS); empty: the preset named by --xela.fingertip_map.
    fake_layout: str = ""
    # Show whole sensors (every taxel and the fingertip it maps to) instead of the mapped fingertips.
    scan: bool = False
    # Taxels listed per fingertip (or per sensor with --scan).
    top_n: int = 5
    # |delta| (counts, vector norm over x, y, z) from which a taxel counts as responding.
    press_threshold: float = 200.0
    # Seconds to run, then print one report and exit; 0 runs until Ctrl-C.
    duration_s: float = 0.0
    # Seconds between screen refreshes.
    refresh_s: float = 0.25
    log_level: str = "INFO"


def demo_press_source(
    profile: HandProfile, start_s: float, period_s: float = 2.0
) -> Callable[[float], npt.NDArray[np.float64]]:
    """A fake source whose press (+z on the middle taxel of one tip) moves to the next tip every period."""
    from tasa_data.drivers.xela.fake import resting_source

    rest = resting_source(profile)
    centre = profile.taxels_per_tip // 2
    z = AXES.index("z")
    t0 = time.monotonic()

    def source(t: float) -> npt.NDArray[np.float64]:
        counts = rest(t)
        elapsed = t - t0 - start_s
        if elapsed >= 0:
            tip = int(elapsed / period_s) % profile.n_tips
            counts[tip, centre, z] += 2000.0
        return counts

    return source


def _bar(profile: HandProfile, delta_norm: npt.NDArray[np.floating[Any]], threshold: float) -> list[str]:
    """The tip's taxel layout, one character per taxel: '.' quiet, 'o' responding, '#' strongly."""
    lines, k = [], 0
    width = max(profile.taxel_rows)
    for count in profile.taxel_rows:
        chars = []
        for _ in range(count):
            d = delta_norm[k]
            chars.append("#" if d >= 4 * threshold else "o" if d >= threshold else ".")
            k += 1
        lines.append(" " * (width - count) + " ".join(chars))
    return lines


def tips_report(stream: XelaStream, cfg: XelaCheckConfig) -> str:
    """Per fingertip: the top-N taxels by |delta| from the baseline, and the layout map."""
    h = stream.health()
    out = [_health_line(h)]
    sample = stream.latest()
    if sample is None:
        out.append("  no frames yet")
        return "\n".join(out)
    fmap = stream.fingertip_map
    norms = np.linalg.norm(sample.values, axis=2)
    for i, tip in enumerate(stream.profile.tip_names):
        order = np.argsort(-norms[i])[: cfg.top_n]
        src = fmap.sources[i]
        out.append(f"{tip} (sensor {src.sensor}):")
        cells = [
            f"t{k:02d}[{src.taxels[k]}] |d|={norms[i, k]:7.0f} ({', '.join(f'{v:+.0f}' for v in sample.values[i, k])})"
            for k in order
        ]
        layout = _bar(stream.profile, norms[i], cfg.press_threshold)
        for j in range(max(len(cells), len(layout))):
            left = layout[j] if j < len(layout) else ""
            right = cells[j] if j < len(cells) else ""
            out.append(f"  {left:<{2 * max(stream.profile.taxel_rows)}}  {right}")
    return "\n".join(out)


def _health_line(h: dict[str, Any]) -> str:
    age = "-" if h["age_s"] is None else f"{h['age_s'] * 1e3:.0f} ms"
    rejected = ", ".join(f"{k} {v}" for k, v in h["rejected"].items() if v) or "0"
    return (
        f"XELA {h['url']}  frames {h['frames_received']}  rate {h['rate_hz']:.1f} Hz  age {age}  "
        f"dropped {h['dropped']}  rejected {rejected}  reconnects {h['reconnects']}"
        f"{'  STALE' if h['stale'] else ''}{'' if h['baseline_set'] else '  (no baseline: raw counts)'}"
    )


def _run_tips(cfg: XelaCheckConfig, profile: HandProfile, url: str) -> int:
    stream = XelaStream(_with_url(cfg.xela, url), profile)
    try:
        stream.connect()
    except XelaConnectionError as e:
        raise CliError(str(e)) from None
    try:
        print(f"capturing the baseline for {cfg.xela.baseline_s:g} s: keep the fingers free", file=sys.stderr)
        try:
            stream.capture_baseline()
        except XelaError as e:
            raise CliError(str(e)) from None
        _loop(cfg, lambda: tips_report(stream, cfg))
        report = tips_report(stream, cfg)
        frames = stream.health()["frames_received"]
    finally:
        stream.disconnect()
    if cfg.duration_s > 0:
        print(report)
    if not frames:
        raise CliError(f"no frames from {url}")
    return 0


def _loop(cfg: XelaCheckConfig, render: Callable[[], str]) -> None:
    """Refresh `render()` until duration_s (or Ctrl-C when it is 0); one-shot mode renders at the end only."""
    live = cfg.duration_s <= 0
    tty = sys.stdout.isatty()
    end = math.inf if live else time.monotonic() + cfg.duration_s
    try:
        while time.monotonic() < end:
            if live:
                print((_CLEAR if tty else "\n") + render(), flush=True)
            time.sleep(min(cfg.refresh_s, max(0.0, end - time.monotonic())))
    except KeyboardInterrupt:
        if not live:
            raise


# ----- --scan: whole sensors -----
class _SensorScan:
    """Every taxel of every sensor (not only the mapped tips): baseline, then top-N |delta| with labels."""

    def __init__(self, cfg: XelaCheckConfig, url: str, fmap: FingertipMap) -> None:
        self.cfg, self.url, self.fmap = cfg, url, fmap
        self.baseline: dict[str, npt.NDArray[np.float32]] = {}
        self.latest: dict[str, npt.NDArray[np.float32]] = {}
        self.frames = 0
        self.rejected = 0

    def feed(self, message: str | bytes) -> None:
        import json

        from tasa_data.drivers.xela.protocol import XelaFrameError, decode_sensor

        try:
            doc = json.loads(message)
        except ValueError:
            self.rejected += 1
            return
        if not isinstance(doc, dict) or isinstance(doc.get("message"), str):
            return
        for key, obj in doc.items():
            if isinstance(obj, dict) and ("integer" in obj or "data" in obj):
                try:
                    values, _ = decode_sensor(obj, key)
                except XelaFrameError:
                    self.rejected += 1
                    continue
                self.latest[key] = values
        self.frames += 1

    def report(self) -> str:
        out = [f"XELA {self.url}  frames {self.frames}  rejected {self.rejected}  (scan: whole sensors)"]
        for key in sorted(self.latest, key=lambda k: (len(k), k)):
            values = self.latest[key]
            base = self.baseline.get(key)
            delta = values - base if base is not None and base.shape == values.shape else values
            norms = np.linalg.norm(delta, axis=1)
            out.append(f"sensor {key} ({values.shape[0]} taxels):")
            for k in np.argsort(-norms)[: self.cfg.top_n]:
                label = self.fmap.label(key, int(k)) or "-"
                out.append(f"  taxel {int(k):4d}  {label:<16} |d|={norms[k]:7.0f}")
        return "\n".join(out)


def _run_scan(cfg: XelaCheckConfig, profile: HandProfile, url: str) -> int:
    from websockets.exceptions import WebSocketException
    from websockets.sync.client import connect

    fmap = cfg.xela.validate(profile)
    scan = _SensorScan(cfg, url, fmap)
    try:
        ws_cm = connect(
            url,
            open_timeout=cfg.xela.connect_timeout_s,
            max_size=cfg.xela.max_message_bytes,
            close_timeout=1.0,
            proxy=None,
        )
        ws = ws_cm.__enter__()
    except (OSError, TimeoutError, WebSocketException) as e:
        raise CliError(f"cannot connect to XELA server at {url}: {e}") from None
    try:

        def pump(until: float) -> None:
            while time.monotonic() < until:
                try:
                    scan.feed(ws.recv(timeout=max(0.01, until - time.monotonic())))
                except TimeoutError:
                    return

        print(f"capturing the baseline for {cfg.xela.baseline_s:g} s: keep the fingers free", file=sys.stderr)
        sums: dict[str, list[npt.NDArray[np.float32]]] = {}
        end = time.monotonic() + cfg.xela.baseline_s
        while time.monotonic() < end:
            pump(min(end, time.monotonic() + 0.05))
            for key, values in scan.latest.items():
                sums.setdefault(key, []).append(values)
        scan.baseline = {
            k: np.asarray(np.mean(np.stack(v), axis=0), dtype=np.float32)
            for k, v in sums.items()
            if len({a.shape for a in v}) == 1
        }

        def render() -> str:
            pump(time.monotonic() + cfg.refresh_s / 2)
            return scan.report()

        if cfg.duration_s > 0:
            # One shot: keep reading for the whole duration, so the report shows the latest frame (frames left
            # unread queue up in the socket, and a short read at the end would report one from its start).
            pump(time.monotonic() + cfg.duration_s)
            print(scan.report())
        else:
            _loop(cfg, render)
    finally:
        ws_cm.__exit__(None, None, None)
    if not scan.frames:
        raise CliError(f"no frames from {url}")
    return 0


def _with_url(xela: XelaConfig, url: str) -> XelaConfig:
    from dataclasses import replace

    return replace(xela, url=url)


def check(cfg: XelaCheckConfig) -> int:
    """The tasa-xela command: validate, optionally start the fake, run the tips view or the scan."""
    try:
        profile = get_profile(cfg.profile)
    except ValueError as e:
        raise CliError(str(e)) from None
    if cfg.top_n <= 0 or cfg.refresh_s <= 0 or cfg.duration_s < 0:
        raise CliError("top_n and refresh_s must be positive and duration_s >= 0")
    try:
        cfg.xela.validate(profile)
    except XelaError as e:
        raise CliError(str(e)) from None
    run = _run_scan if cfg.scan else _run_tips
    if not cfg.fake:
        return run(cfg, profile, cfg.xela.url)

    from tasa_data.drivers.xela.fake import LAYOUTS, FakeXelaServer

    layout = cfg.fake_layout or (cfg.xela.fingertip_map if cfg.xela.fingertip_map in LAYOUTS else PER_TIP)
    if layout not in LAYOUTS:
        raise CliError(f"unknown fake layout {layout!r}; choose from {', '.join(LAYOUTS)}")
    source = demo_press_source(profile, start_s=cfg.xela.baseline_s + 0.5)
    with FakeXelaServer(layout=layout, source=source, profile=profile) as server:
        log.info("fake XELA server (%s layout) at %s", layout, server.url)
        return run(cfg, profile, server.url)


def main(argv: list[str] | None = None) -> int:
    return run_main(check, XelaCheckConfig, "tasa-xela", argv, dict_fields=("xela.fingertip_map",))
