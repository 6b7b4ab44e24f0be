"""Independent random streams per episode: an episode's sensor noise, operator, object placement and stamps."""

from __future__ import annotations

import numpy as np

STREAMS = ("sensor", "operator", "object", "timing", "dart")


def episode_rng(seed: int, stream: str) -> np.random.Generator:
    """The random stream `stream` of the episode with this seed (independent of every other stream)."""
    return np.random.default_rng([int(seed), STREAMS.index(stream)])
