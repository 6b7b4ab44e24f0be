"""Independent random streams per episode: sensor noise, operator, object placement, stamps, DART and the grasp."""

from __future__ import annotations

import numpy as np

# New streams go at the end: a stream's index seeds it, so the earlier streams keep their draws.
STREAMS = ("sensor", "operator", "object", "timing", "dart", "grip")


def episode_rng(seed: int, stream: str) -> np.random.Generator:
    """The random stream `stream` of the episode with this seed (independent of every other stream)."""
    return np.random.default_rng([int(seed), STREAMS.index(stream)])
