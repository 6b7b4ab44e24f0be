"""The Rerun blueprint: joints on the left, taxel heatmaps and the 3-D hand in the middle, forces and timing right."""

from __future__ import annotations

from typing import Any

from tasa_data.hand import HandProfile
from tasa_data.viz.logger import heatmap_entity


def episode_blueprint(profile: HandProfile, with_selftouch: bool = False, live: bool = False) -> Any:
    """A blueprint laying out the entities of viz/logger.py for this hand profile."""
    import rerun.blueprint as rrb

    channels = ("rt", "self", "error") if with_selftouch else ("rt",)
    heatmaps = [
        rrb.Spatial2DView(origin=heatmap_entity(tip, ch), name=f"{tip} {ch}")
        for tip in profile.tip_names
        for ch in channels
    ]
    force_views = [rrb.TimeSeriesView(origin=f"/force/{tip}", name=f"{tip} average force") for tip in profile.tip_names]
    right = [*force_views, rrb.TimeSeriesView(origin="/timing", name="stream timing (ms)")]
    if live:
        right.append(rrb.TimeSeriesView(origin="/health", name="driver health"))
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Vertical(
                rrb.TimeSeriesView(origin="/joints/state", name="measured joints q (rad)"),
                rrb.TimeSeriesView(origin="/joints/action", name="joint targets (rad)"),
            ),
            rrb.Vertical(
                rrb.Spatial3DView(origin="/hand", name="fingertip forces"),
                rrb.Grid(*heatmaps, grid_columns=len(channels)),
                row_shares=[3, 2],
            ),
            rrb.Vertical(*right),
            column_shares=[2, 3, 2],
        ),
        rrb.TimePanel(state="collapsed" if live else "expanded"),
        collapse_panels=False,
    )
