"""Configuration of the factor-graph backend (the ``backend:`` section)."""

from __future__ import annotations

from dataclasses import dataclass

from monoslam.filters.configuration import setting


@dataclass(frozen=True)
class BackendConfig:
    """Backend parameters."""

    kind: str = setting("none", choices=("none", "isam2", "batch"), doc="which optimiser")
