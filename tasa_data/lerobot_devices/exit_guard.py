"""Disconnect-at-exit for the LeRobot plugins: a device left connected is shut down safely when Python exits.

Stock lerobot scripts connect the teleoperator, then the robot, outside their try/finally: when the robot
fails to connect, the teleoperator is never disconnected, and lerobot's `__del__` safety net only runs
during interpreter finalization, when the background threads a clean shutdown waits on are frozen (the
process hangs). An `atexit` hook runs before that, while those threads still run.
"""

from __future__ import annotations

import atexit
import logging
import weakref
from collections.abc import Callable
from typing import Any

log = logging.getLogger(__name__)


def disconnect_at_exit(device: Any) -> Callable[[], None]:
    """Call `device.disconnect()` at exit unless the returned function (unregister) was called first."""
    ref = weakref.ref(device)

    def _at_exit() -> None:
        dev = ref()
        if dev is not None and dev.is_connected:
            log.warning("%s still connected at exit: disconnecting it", dev)
            try:
                dev.disconnect()
            except Exception:  # exit must go on; the drivers' own exit hooks still turn the hand off
                log.exception("disconnecting %s at exit failed", dev)

    atexit.register(_at_exit)
    return lambda: atexit.unregister(_at_exit)
