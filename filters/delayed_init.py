"""Davison's delayed feature initialisation, driven frame by frame for the front end.

Each partially initialised feature is a :class:`~monoslam.filters.particles.DepthParticles`
set outside the EKF state plus its patch. Every frame its patch is searched inside the box
that bounds the hypotheses' ellipses (a segment of the epipolar line, Davison 2003 sec. 5),
the particles are re-weighted by the match, and a converged set is promoted to an XYZ
feature of the state. SceneLib keeps one feature in initialisation at a time; here up to
``max_partial`` are kept, so that the map refills at a useful rate.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .camera import CameraModel
from .inverse_depth import FeatureInitConfig
from .particles import DepthParticles
from .patches import FeatureAppearance
from .search import SearchConfig, active_search


@dataclass
class PartialFeature:
    """A feature whose depth is still a particle set."""

    particles: DepthParticles
    appearance: FeatureAppearance
    uv_last_px: np.ndarray


@dataclass(frozen=True)
class Promotion:
    """A converged partial feature, ready for ``FilterState.add_feature(XYZ, ...)``."""

    appearance: FeatureAppearance
    uv_px: np.ndarray
    y: np.ndarray
    dy_dxv: np.ndarray
    dy_dm: np.ndarray
    R_m: np.ndarray


class DelayedInitialiser:
    """The partial features of one front end.

    Args:
        camera: the camera model.
        config: the feature-initialisation section (``particles_*`` fields).
        search: active-search settings (NCC threshold, largest box).
        sigma_px: pixel noise std.
        rng: generator for the particles' resampling.
    """

    def __init__(self, camera: CameraModel, config: FeatureInitConfig, search: SearchConfig,
                 sigma_px: float, rng: np.random.Generator) -> None:
        self.camera = camera
        self.config = config
        self.search = search
        self.sigma_px = sigma_px
        self.rng = rng
        self.partials: list[PartialFeature] = []

    def pixels(self) -> np.ndarray:
        """(K, 2) last pixels of the partial features (new corners keep away from them)."""
        if not self.partials:
            return np.zeros((0, 2))
        return np.array([p.uv_last_px for p in self.partials])

    def start(self, x_v: np.ndarray, P_vv: np.ndarray, uv_px: np.ndarray,
              appearance: FeatureAppearance) -> None:
        """Begin initialising a feature first seen at ``uv_px`` (2,)."""
        particles = DepthParticles(x_v, P_vv, uv_px, self.camera, self.config, self.rng,
                                   self.sigma_px)
        self.partials.append(PartialFeature(particles, appearance, np.asarray(uv_px, float)))

    def step(self, gray: np.ndarray, x_v: np.ndarray, P_vv: np.ndarray) -> list[Promotion]:
        """Search, re-weight, and return the features that converged this frame (those
        that expired or failed are dropped)."""
        if not self.partials:
            return []
        boxes = [p.particles.search_box(x_v, P_vv, self.camera, self.sigma_px)
                 for p in self.partials]
        n = len(self.partials)
        centres = np.full((n, 2), -1e6)  # off-image: not searched
        S = np.tile(np.eye(2), (n, 1, 1))
        for i, box in enumerate(boxes):
            if box is None:
                continue
            u0, v0, u1, v1 = box
            centres[i] = [(u0 + u1) / 2, (v0 + v1) / 2]
            # an ellipse whose gate bounds the box: half extent^2 = gate * S_ii
            S[i] = np.diag([((u1 - u0) / 2) ** 2 + 1.0, ((v1 - v0) / 2) ** 2 + 1.0])
            S[i] /= self.search.gate_chi2
        templates = [p.appearance.descriptor for p in self.partials]
        result = active_search(gray, centres, S, templates, self.search)
        promoted: list[Promotion] = []
        kept: list[PartialFeature] = []
        for i, part in enumerate(self.partials):
            uv = result.uv_px[i] if result.found[i] else None
            part.particles.update(x_v, P_vv, self.camera, uv, self.sigma_px)
            if uv is not None:
                part.uv_last_px = uv.copy()
            if uv is not None and part.particles.converged:
                y, dy_dxv, dy_dm, R_m = part.particles.to_xyz_feature(
                    x_v, uv, self.camera, self.sigma_px)
                promoted.append(Promotion(part.appearance, uv.copy(), y, dy_dxv, dy_dm, R_m))
            elif not part.particles.expired:
                kept.append(part)
        self.partials = kept
        return promoted
