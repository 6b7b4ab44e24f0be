"""The Rerun episode logger: joints, taxel heatmaps, 3-D fingertip force arrows and stream timing.

One `EpisodeLogger` serves both `tasa-viz` (a whole episode from a dataset, scalars sent as columns)
and live recording (`LiveDisplay`, one frame at a time). It is fed arrays keyed like the dataset
contract (`observation.state`, `observation.tactile`, `action`, `timing.*_ns`) and never reads a file
or a device itself. Entity paths are the constants below; the blueprint and the tests use them too.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np

from tasa_data.hand import TIMING_STREAMS, HandProfile, timing_key
from tasa_data.viz.geometry import FingerChains, TaxelFrames, flat_taxel_frames
from tasa_data.viz.heatmap import TaxelGrid

FRAME_TIMELINE = "frame"
TIME_TIMELINE = "time"

STATE_KEY = "observation.state"
TACTILE_KEY = "observation.tactile"
ACTION_KEY = "action"
SELFTOUCH_KEY = "selftouch"  # optional: predicted self-touch (n_tactile) per frame


def joint_entity(kind: str, joint: str) -> str:
    """`joints/state/index_0`, `joints/action/index_0`."""
    return f"joints/{kind}/{joint}"


def heatmap_entity(tip: str, channel: str = "rt") -> str:
    """`tactile/index_tip/rt` (raw), `.../self` (predicted), `.../error` (RT - Self)."""
    return f"tactile/{tip}/{channel}"


def force_entity(tip: str, channel: str = "rt") -> str:
    """Average taxel force magnitude of a tip: `force/index_tip/rt`, `.../self`, `.../error`."""
    return f"force/{tip}/{channel}"


def arrows_entity(tip: str) -> str:
    return f"hand/{tip}/forces"


def taxels_entity(tip: str) -> str:
    return f"hand/{tip}/taxels"


def timing_entity(stream: str) -> str:
    """Age of a stream's sample at the tick (ms), or `timing/tick_interval_ms`."""
    return f"timing/{stream}_age_ms" if stream != "tick" else "timing/tick_interval_ms"


# Plot colours (RGB), not dimensions: the tactile channels and the joint series.
CHANNEL_COLOURS = {"rt": (30, 30, 30), "self": (31, 119, 180), "error": (214, 39, 40)}
JOINT_SERIES_COLOURS = {"state": (31, 119, 180), "action": (255, 127, 14)}


class EpisodeLogger:
    """Logs frames of one hand profile to a Rerun recording stream.

    recording: an `rr.RecordingStream` (file sink, viewer, or memory). taxel_frames: FK seam (see
    viz/geometry.py); flat patches when None. finger_chains: optional link polylines. force_scale:
    arrow length in metres per a.u. heat_max: colour-scale top of the heatmaps in a.u. (None: the
    episode's 99th percentile of taxel magnitudes; live: 200 a.u. until a larger value is seen).
    """

    def __init__(
        self,
        recording: Any,
        profile: HandProfile,
        taxel_frames: TaxelFrames | None = None,
        finger_chains: FingerChains | None = None,
        force_scale: float = 1e-4,
        heat_max: float | None = None,
    ) -> None:
        self.rec = recording
        self.profile = profile
        self.taxel_frames = taxel_frames or flat_taxel_frames(profile)
        self.finger_chains = finger_chains
        self.force_scale = float(force_scale)
        self.heat_max = heat_max
        self.grids = [TaxelGrid(tip) for tip in profile.fingertips]
        self._setup_done = False
        self._last_tick_ns: int | None = None

    # ----- static description -----
    def log_setup(self, with_selftouch: bool = False) -> None:
        """Series names and colours (static), logged once per recording."""
        import rerun as rr

        if self._setup_done:
            return
        for kind, colour in JOINT_SERIES_COLOURS.items():
            for j in self.profile.joint_names:
                self.rec.log(joint_entity(kind, j), rr.SeriesLines(colors=[colour], names=[f"{j} {kind}"]), static=True)
        channels = ("rt", "self", "error") if with_selftouch else ("rt",)
        for tip in self.profile.tip_names:
            for ch in channels:
                self.rec.log(
                    force_entity(tip, ch),
                    rr.SeriesLines(colors=[CHANNEL_COLOURS[ch]], names=[f"{tip} {ch}"]),
                    static=True,
                )
        self._setup_done = True

    # ----- helpers -----
    def _tip_values(self, tactile: np.ndarray) -> np.ndarray:
        """(tips, taxels, 3) from a flattened tactile vector."""
        return np.asarray(tactile, dtype=np.float64).reshape(self.profile.tactile_shape)

    def _log_images_and_arrows(
        self, q: np.ndarray, tactile: np.ndarray, selftouch: np.ndarray | None, vmax: float
    ) -> None:
        import rerun as rr

        forces = self._tip_values(tactile)
        mags = np.linalg.norm(forces, axis=-1)
        pos, rot = self.taxel_frames(np.asarray(q, dtype=np.float64))
        pred = None if selftouch is None else self._tip_values(selftouch)
        for i, tip in enumerate(self.profile.tip_names):
            self.rec.log(heatmap_entity(tip, "rt"), rr.Image(self.grids[i].paint(mags[i], vmax)))
            if pred is not None:
                self.rec.log(
                    heatmap_entity(tip, "self"), rr.Image(self.grids[i].paint(np.linalg.norm(pred[i], axis=-1), vmax))
                )
                err = np.linalg.norm(forces[i] - pred[i], axis=-1)
                self.rec.log(heatmap_entity(tip, "error"), rr.Image(self.grids[i].paint(err, vmax)))
            vectors = np.einsum("kij,kj->ki", rot[i], forces[i]) * self.force_scale
            self.rec.log(taxels_entity(tip), rr.Points3D(pos[i], radii=0.0008, colors=[(150, 150, 150)]))
            self.rec.log(arrows_entity(tip), rr.Arrows3D(origins=pos[i], vectors=vectors, colors=[(214, 39, 40)]))
        if self.finger_chains is not None:
            for finger, pts in self.finger_chains(np.asarray(q, dtype=np.float64)).items():
                self.rec.log(f"hand/links/{finger}", rr.LineStrips3D([np.asarray(pts)], radii=0.002))

    def _set_time(self, index: int, seconds: float) -> None:
        self.rec.set_time(FRAME_TIMELINE, sequence=int(index))
        self.rec.set_time(TIME_TIMELINE, duration=float(seconds))

    # ----- a whole episode -----
    def log_episode(
        self,
        frames: Mapping[str, np.ndarray],
        fps: float,
        selftouch: np.ndarray | None = None,
        contact: np.ndarray | None = None,
    ) -> int:
        """Log every frame of an episode; returns the number of frames. Scalars go as columns (fast)."""
        import rerun as rr

        q = np.asarray(frames[STATE_KEY], dtype=np.float64)
        tactile = np.asarray(frames[TACTILE_KEY], dtype=np.float64)
        T = q.shape[0]
        if tactile.shape != (T, self.profile.n_tactile):
            raise ValueError(
                f"observation.tactile has shape {tactile.shape}, expected ({T}, {self.profile.n_tactile}) for "
                f"this hand profile"
            )
        self.log_setup(with_selftouch=selftouch is not None)
        tick_key = timing_key("tick")
        if tick_key in frames:
            tick = np.asarray(frames[tick_key], dtype=np.int64).reshape(-1)
            seconds = (tick - tick[0]) / 1e9
        else:
            seconds = np.arange(T) / float(fps)
        indexes = [
            rr.TimeColumn(FRAME_TIMELINE, sequence=np.arange(T)),
            rr.TimeColumn(TIME_TIMELINE, duration=seconds),
        ]

        def column(path: str, values: np.ndarray) -> None:
            self.rec.send_columns(path, indexes=indexes, columns=rr.Scalars.columns(scalars=values))

        for j, name in enumerate(self.profile.joint_names):
            column(joint_entity("state", name), q[:, j])
            if ACTION_KEY in frames:
                column(joint_entity("action", name), np.asarray(frames[ACTION_KEY], dtype=np.float64)[:, j])
        traces = {"rt": average_force(tactile, self.profile)}
        if selftouch is not None:
            selftouch = np.asarray(selftouch, dtype=np.float64)
            traces["self"] = average_force(selftouch, self.profile)
            traces["error"] = average_force(tactile - selftouch, self.profile)
        for ch, tr in traces.items():
            for i, tip in enumerate(self.profile.tip_names):
                column(force_entity(tip, ch), tr[:, i])
        if contact is not None:
            for i, tip in enumerate(self.profile.tip_names):
                column(f"force/{tip}/contact", np.asarray(contact)[:, i].astype(np.float64))
        if tick_key in frames:
            tick = np.asarray(frames[tick_key], dtype=np.int64).reshape(-1)
            column(timing_entity("tick"), np.diff(tick, prepend=tick[0]) / 1e6)
            for stream in TIMING_STREAMS:
                key = timing_key(stream)
                if stream != "tick" and key in frames:
                    column(timing_entity(stream), (tick - np.asarray(frames[key]).reshape(-1)) / 1e6)
        mags = np.linalg.norm(tactile.reshape(T, *self.profile.tactile_shape), axis=-1)
        vmax = self.heat_max or max(1.0, float(np.quantile(mags, 0.99)))
        for t in range(T):
            self._set_time(t, seconds[t])
            self._log_images_and_arrows(q[t], tactile[t], None if selftouch is None else selftouch[t], vmax)
        return T

    # ----- one live frame -----
    def log_frame(
        self,
        index: int,
        frame: Mapping[str, Any],
        health: Mapping[str, Any] | None = None,
        seconds: float | None = None,
    ) -> None:
        """Log one frame (live display): the same entities as `log_episode`, plus driver health."""
        import rerun as rr

        selftouch = frame.get(SELFTOUCH_KEY)
        self.log_setup(with_selftouch=selftouch is not None)
        tick_ns = frame.get(timing_key("tick"))
        tick = None if tick_ns is None else int(np.asarray(tick_ns).reshape(-1)[0])
        self._set_time(index, seconds if seconds is not None else (index / 10.0 if tick is None else tick / 1e9))
        q = np.asarray(frame[STATE_KEY], dtype=np.float64)
        tactile = np.asarray(frame[TACTILE_KEY], dtype=np.float64)
        for j, name in enumerate(self.profile.joint_names):
            self.rec.log(joint_entity("state", name), rr.Scalars(q[j]))
            if ACTION_KEY in frame:
                self.rec.log(joint_entity("action", name), rr.Scalars(float(np.asarray(frame[ACTION_KEY])[j])))
        trace = average_force(tactile[None, :], self.profile)[0]
        for i, tip in enumerate(self.profile.tip_names):
            self.rec.log(force_entity(tip, "rt"), rr.Scalars(float(trace[i])))
        if selftouch is not None:
            st = np.asarray(selftouch, dtype=np.float64)[None, :]
            for ch, tr in (
                ("self", average_force(st, self.profile)[0]),
                ("error", average_force(tactile[None, :] - st, self.profile)[0]),
            ):
                for i, tip in enumerate(self.profile.tip_names):
                    self.rec.log(force_entity(tip, ch), rr.Scalars(float(tr[i])))
        if tick is not None:
            if self._last_tick_ns is not None:
                self.rec.log(timing_entity("tick"), rr.Scalars((tick - self._last_tick_ns) / 1e6))
            self._last_tick_ns = tick
            for stream in TIMING_STREAMS:
                key = timing_key(stream)
                if stream != "tick" and key in frame:
                    age = (tick - int(np.asarray(frame[key]).reshape(-1)[0])) / 1e6
                    self.rec.log(timing_entity(stream), rr.Scalars(age))
        for path, value in _numeric_leaves(health or {}, "health"):
            self.rec.log(path, rr.Scalars(value))
        mags = np.linalg.norm(self._tip_values(tactile), axis=-1)
        if self.heat_max is None:
            self._live_max = max(getattr(self, "_live_max", 200.0), float(mags.max(initial=0.0)))
        vmax = self.heat_max or self._live_max
        self._log_images_and_arrows(q, tactile, selftouch, vmax)


def average_force(tactile: np.ndarray, profile: HandProfile) -> np.ndarray:
    """(T, tips) mean taxel force magnitude (a.u.): the same trace as the self-touch figure's."""
    t = np.asarray(tactile, dtype=np.float64)
    return np.linalg.norm(t.reshape(t.shape[0], *profile.tactile_shape), axis=-1).mean(axis=-1)


def _numeric_leaves(d: Mapping[str, Any], prefix: str) -> list[tuple[str, float]]:
    """Flatten nested health dicts to (entity path, value) for every finite number (bools as 0/1)."""
    out: list[tuple[str, float]] = []
    for key, value in d.items():
        path = f"{prefix}/{key}"
        if isinstance(value, Mapping):
            out.extend(_numeric_leaves(value, path))
        elif isinstance(value, bool | int | float | np.integer | np.floating):
            v = float(value)
            if np.isfinite(v):
                out.append((path, v))
    return out
