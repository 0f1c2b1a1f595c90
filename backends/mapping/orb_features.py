"""ORB corners and binary descriptors of one image (Rublee et al. 2011, through OpenCV).

:func:`extract` detects ORB keypoints and, optionally, adds keypoints at given pixels (the
EKF's measured features, so that the filter's own landmarks get descriptors too). OpenCV's
``ORB.compute`` keeps the angle of a provided keypoint as given, so the orientation of an
added keypoint is computed here the way ORB does it: the intensity centroid of a disc of
radius 15 px (Rosin 1999; Rublee et al. 2011 sec. 3.2).

Every keypoint is also kept undistorted: ``xy_n`` are normalised image coordinates
(x/z, y/z) of its ray, so the geometry (triangulation, PnP) works with every lens model of
:class:`CameraModel` through an ideal pinhole.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from monoslam.filters.camera import CameraModel

from .config import OrbConfig

DESCRIPTOR_BYTES = 32
_HALF_PATCH = 15  # ORB's orientation disc radius and descriptor patch half size
_BORDER_PX = 19   # OpenCV drops keypoints closer than ~this to the border


@dataclass(frozen=True)
class ImageFeatures:
    """Keypoints of one image.

    Attributes:
        uv_px: (N, 2) float64 pixel positions (distorted, as observed).
        xy_n: (N, 2) float64 normalised undistorted coordinates of their rays.
        descriptors: (N, 32) uint8 ORB descriptors.
        ekf_ids: (N,) int64 EKF feature id of a keypoint placed at an EKF measurement,
            -1 for a detected ORB keypoint.
        octave: (N,) int64 pyramid level a keypoint was detected at (0 for one placed at
            an EKF measurement, whose pixel is sub-pixel accurate); None when unknown (a
            loaded map): every keypoint counts as level 0.
    """

    uv_px: np.ndarray
    xy_n: np.ndarray
    descriptors: np.ndarray
    ekf_ids: np.ndarray
    octave: np.ndarray | None = None

    def __len__(self) -> int:
        return int(self.uv_px.shape[0])


def _disc_offsets() -> tuple[np.ndarray, np.ndarray]:
    r = np.arange(-_HALF_PATCH, _HALF_PATCH + 1)
    dx, dy = np.meshgrid(r, r)
    inside = dx**2 + dy**2 <= _HALF_PATCH**2
    return dx[inside], dy[inside]


_DX, _DY = _disc_offsets()


def orientation_deg(gray: np.ndarray, uv_px: np.ndarray) -> np.ndarray:
    """(N,) ORB orientation in degrees [0, 360) of the intensity centroid at (N, 2) pixels
    (rounded to whole pixels; callers keep them ``_BORDER_PX`` from the border)."""
    u = np.rint(uv_px[:, 0]).astype(int)
    v = np.rint(uv_px[:, 1]).astype(int)
    patch = gray[v[:, None] + _DY[None, :], u[:, None] + _DX[None, :]].astype(np.float64)
    m10 = patch @ _DX.astype(np.float64)
    m01 = patch @ _DY.astype(np.float64)
    return np.asarray(np.degrees(np.arctan2(m01, m10)) % 360.0)


class OrbExtractor:
    """One configured ORB detector; :meth:`extract` is thread-unsafe (OpenCV object)."""

    def __init__(self, camera: CameraModel, config: OrbConfig) -> None:
        self.camera = camera
        self.config = config
        self._orb = cv2.ORB_create(  # type: ignore[attr-defined]
            nfeatures=config.features, scaleFactor=config.scale_factor, nlevels=config.levels,
            fastThreshold=config.fast_threshold)

    def extract(self, gray: np.ndarray, extra_uv_px: np.ndarray | None = None,
                extra_ids: np.ndarray | None = None) -> ImageFeatures:
        """ORB keypoints of ``gray`` ((H, W) uint8) plus keypoints at ``extra_uv_px``
        ((M, 2), labelled by ``extra_ids`` (M,)); extra points too near the border are left
        out, and a detected keypoint within 2 px of an extra one is dropped (duplicate)."""
        detected = list(self._orb.detect(gray, None))
        ids: list[int] = [-1] * len(detected)
        if extra_uv_px is not None and len(extra_uv_px):
            assert extra_ids is not None
            uv = np.asarray(extra_uv_px, dtype=np.float64).reshape(-1, 2)
            h, w = gray.shape
            ok = ((uv[:, 0] >= _BORDER_PX) & (uv[:, 0] < w - _BORDER_PX)
                  & (uv[:, 1] >= _BORDER_PX) & (uv[:, 1] < h - _BORDER_PX))
            uv, eids = uv[ok], np.asarray(extra_ids)[ok]
            if len(uv):
                if detected:
                    pts = np.array([k.pt for k in detected])
                    d2 = ((pts[:, None, :] - uv[None, :, :]) ** 2).sum(-1).min(1)
                    keep = np.flatnonzero(d2 > 4.0)
                    detected = [detected[i] for i in keep]
                    ids = [-1] * len(detected)
                angles = orientation_deg(gray, uv)
                for (u, v), a, fid in zip(uv, angles, eids):
                    detected.append(cv2.KeyPoint(float(u), float(v), 31.0, float(a), 1e3, 0))
                    ids.append(int(fid))
        if not detected:
            return empty_features()
        # compute() may drop keypoints (border) and reorders nothing else; match by class_id
        for n, k in enumerate(detected):
            k.class_id = n
        kept, desc = self._orb.compute(gray, detected)
        if desc is None or not kept:
            return empty_features()
        order = np.array([k.class_id for k in kept])
        uv_px = np.array([k.pt for k in kept], dtype=np.float64)
        rays, _ = self.camera.unproject(uv_px)
        return ImageFeatures(uv_px=uv_px, xy_n=rays[:, :2].copy(),
                             descriptors=np.ascontiguousarray(desc, dtype=np.uint8),
                             ekf_ids=np.array(ids, dtype=np.int64)[order],
                             octave=np.array([k.octave for k in kept], dtype=np.int64))


def empty_features() -> ImageFeatures:
    return ImageFeatures(np.zeros((0, 2)), np.zeros((0, 2)),
                         np.zeros((0, DESCRIPTOR_BYTES), np.uint8), np.zeros(0, np.int64))


_MATCHER = cv2.BFMatcher(cv2.NORM_HAMMING, crossCheck=False)


def match_descriptors(query: np.ndarray, train: np.ndarray, max_hamming: int,
                      ratio: float, train_groups: np.ndarray | None = None
                      ) -> tuple[np.ndarray, np.ndarray]:
    """Nearest-neighbour matches of (N, 32) ``query`` into (M, 32) ``train`` descriptors.

    A match is kept when its Hamming distance is at most ``max_hamming`` and the second
    nearest is farther by the Lowe ratio; with ``train_groups`` (M,), a second nearest in
    the same group (the same map point seen from another keyframe) does not count against
    the first. Each train row is used once (the closest query wins).

    Returns:
        (K,) query indices and (K,) train indices.
    """
    if len(query) == 0 or len(train) == 0:
        return np.zeros(0, int), np.zeros(0, int)
    k = 2 if len(train) > 1 else 1
    knn = _MATCHER.knnMatch(query, train, k=k)
    qi, ti, dist = [], [], []
    for pair in knn:
        if not pair:
            continue
        best = pair[0]
        if best.distance > max_hamming:
            continue
        if len(pair) > 1:
            second = pair[1]
            same = (train_groups is not None
                    and train_groups[second.trainIdx] == train_groups[best.trainIdx])
            if not same and best.distance > ratio * second.distance:
                continue
        qi.append(best.queryIdx)
        ti.append(best.trainIdx)
        dist.append(best.distance)
    if not qi:
        return np.zeros(0, int), np.zeros(0, int)
    q, t, d = np.array(qi), np.array(ti), np.array(dist)
    order = np.argsort(d, kind="stable")
    _, first = np.unique(t[order], return_index=True)
    keep = np.sort(order[first])
    return q[keep], t[keep]
