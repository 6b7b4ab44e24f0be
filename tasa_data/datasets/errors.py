"""The durable writer's errors: the dataset cannot be written as asked, or another process is writing it."""

from __future__ import annotations


class DatasetWriterError(RuntimeError):
    """The dataset cannot be written as asked; the message names the dataset and what to check."""


class DatasetBusyError(DatasetWriterError):
    """Another process holds the dataset's writer lock."""
