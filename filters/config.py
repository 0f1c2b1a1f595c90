"""Configuration of the EKF front end (the ``frontend:`` section)."""

from __future__ import annotations

from dataclasses import dataclass

from .configuration import setting


@dataclass(frozen=True)
class FrontendConfig:
    """Front-end parameters. Units in each name; defaults follow Civera et al. 2010."""

    sigma_pixel: float = setting(1.0, low=0.05, high=20.0, doc="measurement noise, px")
