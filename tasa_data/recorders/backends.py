"""The backend registry: (device, backend name) -> factory, as python-can maps interface names to bus classes.

It starts with the built-in `real`, `fake` and `sim` backends (`builtin_backends.py`); other backends are
added with `register_backend`. `build_device` is how the `Rig` turns a device's config section into an
unconnected driver.
"""

from __future__ import annotations

from typing import Any

from tasa_data.recorders.builtin_backends import BUILTIN_BACKENDS
from tasa_data.recorders.rig_config import DEVICES
from tasa_data.recorders.rig_context import Factory, RigContext, RigError

_BACKENDS: dict[str, dict[str, Factory]] = {d: dict(BUILTIN_BACKENDS.get(d, {})) for d in DEVICES}


def register_backend(device: str, name: str, factory: Factory) -> None:
    """Make `name` a backend of `device`; factory(context, driver_config) returns an unconnected driver."""
    if device not in _BACKENDS:
        raise ValueError(f"unknown device {device!r}; devices: {', '.join(DEVICES)}")
    _BACKENDS[device][name] = factory


def backends(device: str) -> tuple[str, ...]:
    """The backend names `device` can be built with."""
    return tuple(_BACKENDS[device])


def build_device(device: str, ctx: RigContext, spec: Any) -> Any:
    """The driver of `device` from its config section `spec` (`.backend`, `.config`), not yet connected."""
    table = _BACKENDS[device]
    if spec.backend not in table:
        raise RigError(f"{device} backend {spec.backend!r} is unknown; choose one of {', '.join(table)}")
    return table[spec.backend](ctx, spec.config)
