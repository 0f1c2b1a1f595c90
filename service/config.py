"""Configuration of the live service (the ``service:`` section). Imports no zenoh."""

from __future__ import annotations

from dataclasses import dataclass

from monoslam.filters.configuration import setting


@dataclass(frozen=True)
class ServiceConfig:
    """Service parameters."""

    max_payload_bytes: int = setting(
        64 * 1024 * 1024, low=1024, doc="largest accepted image sample, bytes"
    )
