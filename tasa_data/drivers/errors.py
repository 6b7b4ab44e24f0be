"""Typed driver errors: each device has its own subclass, and every message says what to check."""

from __future__ import annotations


class DriverError(RuntimeError):
    """A device driver could not do what was asked; the message names the device and what to check."""


class DriverConfigError(DriverError, ValueError):
    """A driver configuration value is wrong (raised at load, before any device is touched)."""


class DeviceNotFoundError(DriverError):
    """The device (port, CAN channel, server) is not there or does not answer."""


class StreamStaleError(DriverError):
    """A device's stream stopped delivering fresh samples for longer than allowed."""
