"""Logging set up once for every tasa-data command: one format, a level from `--log-level`."""

from __future__ import annotations

import logging
import sys

LOG_FORMAT = "%(asctime)s %(levelname)-7s %(name)s: %(message)s"
LOG_LEVELS = ("DEBUG", "INFO", "WARNING", "ERROR", "CRITICAL")


class _StderrHandler(logging.StreamHandler):
    """Writes to whatever sys.stderr is at emit time (tests and wrappers replace it)."""

    _tasa = True

    def __init__(self) -> None:
        super().__init__(sys.stderr)

    @property
    def stream(self):
        return sys.stderr

    @stream.setter
    def stream(self, _value) -> None:
        pass


class _ShortTorchcodecWarning(logging.Filter):
    """lerobot logs torchcodec's whole loading traceback when FFmpeg is missing; one line says it all."""

    def filter(self, record: logging.LogRecord) -> bool:
        if "torchcodec" in str(record.msg) and "pyav" in str(record.msg):
            record.msg = "torchcodec cannot be loaded here (no FFmpeg libraries): video features use pyav"
            record.args = ()
            record.levelno, record.levelname = logging.INFO, "INFO"
        return True


def setup_logging(level: str | int = "INFO") -> None:
    """Configure the root logger once (idempotent); later calls only change the level."""
    if isinstance(level, str):
        name = level.upper()
        if name not in LOG_LEVELS:
            raise ValueError(f"unknown log level {level!r}; expected one of {', '.join(LOG_LEVELS)}")
        level = getattr(logging, name)
    root = logging.getLogger()
    if not any(getattr(h, "_tasa", False) for h in root.handlers):
        handler = _StderrHandler()
        handler.setFormatter(logging.Formatter(LOG_FORMAT, datefmt="%H:%M:%S"))
        root.addHandler(handler)
    root.setLevel(level)
    torchcodec_logger = logging.getLogger("lerobot.utils.import_utils")
    if not any(isinstance(f, _ShortTorchcodecWarning) for f in torchcodec_logger.filters):
        torchcodec_logger.addFilter(_ShortTorchcodecWarning())
    logging.getLogger("tasa_data").setLevel(level)
