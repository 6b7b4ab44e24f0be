"""Taxel heatmaps: one fingertip's taxel values painted on its 2-D taxel layout as an RGB image.

The layout comes from the hand profile (rows of 4-5-6-6-5-4 taxels on a uSCu tip, rows centred). Rows
with an odd and an even count are offset by half a pitch, so each taxel covers two pixel columns and
the image is 2 x (widest row) wide: every taxel keeps its true place and the picture is not stretched.
"""

from __future__ import annotations

import numpy as np

from tasa_data.hand import Fingertip


class TaxelGrid:
    """Maps a fingertip's taxels to pixel cells once; `paint` then colours a frame's values quickly."""

    def __init__(self, tip: Fingertip, colormap: str = "inferno") -> None:
        from matplotlib import colormaps

        layout = tip.layout_array()
        ys = np.unique(layout[:, 1])[::-1]  # first row on top
        self.rows = np.searchsorted(-ys, -layout[:, 1])
        x2 = np.rint(2.0 * (layout[:, 0] - layout[:, 0].min())).astype(int)
        self.cols = x2
        self.shape = (len(ys), int(x2.max()) + 2)
        self._lut = (colormaps[colormap](np.linspace(0.0, 1.0, 256))[:, :3] * 255).astype(np.uint8)
        self._blank = np.array((40, 40, 40), dtype=np.uint8)  # cells that are not taxels

    def paint(self, values: np.ndarray, vmax: float) -> np.ndarray:
        """(H, W, 3) uint8 image of per-taxel values (n_taxels,), scaled to [0, vmax]."""
        values = np.asarray(values, dtype=np.float64).ravel()
        idx = np.clip(np.nan_to_num(values / max(vmax, 1e-9)) * 255.0, 0, 255).astype(np.int64)
        img = np.empty((*self.shape, 3), dtype=np.uint8)
        img[:] = self._blank
        colour = self._lut[idx]
        img[self.rows, self.cols] = colour
        img[self.rows, self.cols + 1] = colour
        return img
