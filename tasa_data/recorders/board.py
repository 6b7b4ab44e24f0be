"""The recorder's sample board: `tasa_data.drivers.board` (kept importable from here).

The board sits with the drivers so that a device's reader process publishes into it without importing the
recorder; see that module for the layout.
"""

from __future__ import annotations

from tasa_data.drivers.board import SampleBoard, SlotSpec, shm_dir, shm_file

__all__ = ["SampleBoard", "SlotSpec", "shm_dir", "shm_file"]
