"""Has a training run stopped improving? A loss-trend verdict for metrics.json, the log and the reproduce report.

The paper's schedules (20,000 and 6,000 epochs) are far longer than what fits on a laptop, so runs are
shortened; this tells a user whether the shortened run had flattened out or was cut while still learning.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

# A run whose mean training loss fell by more than this share between the two last windows is still learning.
STILL_IMPROVING_DROP = 0.02
TAIL_SHARE = 0.1


def loss_trend(history: Sequence[dict[str, Any]], tail_share: float = TAIL_SHARE) -> dict[str, Any]:
    """The mean training loss of the last `tail_share` of the epochs against the window just before it.

    Returns `tail_epochs`, `loss_last` and `loss_before` (window means), `relative_drop` ((before - last) /
    before; positive: still falling) and `still_improving` (the drop is over `STILL_IMPROVING_DROP`). With fewer
    than 4 epochs (or a non-finite loss) the verdict is None: too short to tell.
    """
    losses = [float(h["train_loss"]) for h in history if "train_loss" in h]
    w = max(2, round(len(losses) * tail_share))
    if len(losses) < 2 * w or not all(math.isfinite(v) for v in losses[-2 * w :]):
        none = {"loss_last": None, "loss_before": None, "relative_drop": None, "still_improving": None}
        return {"tail_epochs": w, **none}
    last = sum(losses[-w:]) / w
    before = sum(losses[-2 * w : -w]) / w
    drop = (before - last) / before if before > 0 else 0.0
    return {
        "tail_epochs": w,
        "loss_last": last,
        "loss_before": before,
        "relative_drop": drop,
        "still_improving": drop > STILL_IMPROVING_DROP,
    }


def trend_verdict(trend: dict[str, Any] | None) -> str | None:
    """ "still falling", "flat" or "rising" (a rise of more than `STILL_IMPROVING_DROP`); None when too short."""
    if not trend or trend.get("relative_drop") is None:
        return None
    if trend["still_improving"]:
        return "still falling"
    return "rising" if trend["relative_drop"] < -STILL_IMPROVING_DROP else "flat"


def trend_message(trend: dict[str, Any], epochs: int) -> str | None:
    """A warning for the log when the run was cut while still learning; None otherwise."""
    if not trend.get("still_improving"):
        return None
    return (
        f"training loss still falling at the end: {100 * trend['relative_drop']:.1f} % lower over the last "
        f"{trend['tail_epochs']} of {epochs} epochs than over the {trend['tail_epochs']} before; more --epochs "
        "would likely give a better policy"
    )
