"""The first map of the EKF from a multi-view start (``multiview_start``).

:meth:`MultiViewStart.filter_coordinates` gives the camera state at the last view and
every adjusted point in the filter's coordinates with their joint covariance. This module
picks the points the filter carries, cuts their patches from the start frame and builds
the filter and feature store with exactly that mean and covariance:

- **Which points.** The filter measures at most ``max_searched_per_frame`` features per
  frame, and holds at most ``map.max_features``; more points than the smaller of the two
  would only be carried unsearched. Points are taken most precise first (smallest depth
  std over distance, XYZ before inverse depth) and spread over the image: a point closer
  than ``sqrt(W H / (pi n))`` pixels to one taken already (the radius at which n discs
  tile the image) waits for a second pass, so a textured corner of the image does not
  take the whole budget (ORB-SLAM spreads its corners over a grid for the same reason).
- **The covariance.** ``FilterState`` adds features one at a time with a covariance built
  from the camera's (Davison 2007 sec. 3.6); a joint covariance of all points is set by
  adding every block with unit covariance and no correlation (P = I) and then applying
  the change of coordinates x -> x0 + L z with L L^T = P_start (``apply_change_of_
  coordinates``: P <- L I L^T). L is taken from the eigen-decomposition (P_start is only
  positive semi-definite: the gauge of the first view and the baseline fixes directions).
- **The world frame.** The reconstruction's world is its first view. The filter's world
  puts that view at ``T_w_ref`` (identity on the first start; the last pose on a
  re-initialisation, as the single-frame start does), a rigid change of the whole state
  and the patches (``FeatureStore.change_frame``).
"""

from __future__ import annotations

import numpy as np

from .camera import CameraModel
from .config import FrontendConfig
from .delayed_init import DelayedInitialiser
from .features import FeatureStore
from .multiview_start import MultiViewStart
from .patches import make_appearance
from .sim3 import Sim3
from .state import CAMERA_DIM, FeatureKind, FilterState


def choose_points(start: MultiViewStart, n_max: int, image_size: tuple[int, int],
                  usable: np.ndarray | None = None) -> np.ndarray:
    """Indices (K <= n_max,) into ``start.points_w`` of the points the filter carries
    (module docstring), in the order taken. ``image_size`` is (W, H) in pixels;
    ``usable`` (N,) bool leaves out the points it marks False (no patch)."""
    n = start.points_w.shape[0]
    if n_max <= 0 or n == 0:
        return np.zeros(0, dtype=np.intp)
    covs = start.point_covariances()
    centre_w = start.T_w_c[-1, :3, 3]
    ray = start.points_w - centre_w
    dist = np.linalg.norm(ray, axis=1)
    u = ray / dist[:, None]
    rel_sigma = np.sqrt(np.einsum("ni,nij,nj->n", u, covs, u)) / dist
    order = np.lexsort((rel_sigma, ~start.xyz))  # XYZ first, then most precise
    radius = np.sqrt(image_size[0] * image_size[1] / (np.pi * n_max))
    taken: list[int] = []
    waiting: list[int] = []
    if usable is not None:
        order = order[np.asarray(usable, dtype=bool)[order]]
    for i in order:
        if len(taken) >= n_max:
            break
        if taken and np.min(np.linalg.norm(start.uv_px[taken] - start.uv_px[i], axis=1)) < radius:
            waiting.append(int(i))
        else:
            taken.append(int(i))
    taken += waiting[:max(0, n_max - len(taken))]
    return np.asarray(taken, dtype=np.intp)


def _square_root(P: np.ndarray) -> np.ndarray:
    """L (n, n) with L L^T = P for a symmetric positive semi-definite P (n, n)."""
    w, V = np.linalg.eigh(0.5 * (P + P.T))
    return np.asarray(V * np.sqrt(np.clip(w, 0.0, None)))


def start_store(start: MultiViewStart, gray: np.ndarray, camera: CameraModel,
                config: FrontendConfig, T_w_ref: np.ndarray, frame_no: int,
                first_feature_id: int, delayed: DelayedInitialiser | None = None
                ) -> FeatureStore:
    """The filter and feature store of a multi-view start (module docstring).

    Args:
        start: the reconstruction.
        gray: (H, W) uint8 image of the start frame (its last view).
        camera: the camera model.
        config: the front end's configuration (patches, map bounds, search budget).
        T_w_ref: (4, 4) pose in the filter's world of the reconstruction's first view.
        frame_no: the front end's processed-frame count of the start frame.
        first_feature_id: the id of the first feature (ids continue across restarts).
        delayed: the particle initialiser of later features, or None.
    """
    n_max = min(config.max_searched_per_frame, config.map.max_features)
    T_w_c_last = start.T_w_c[-1]
    appearances = [make_appearance(gray, uv, camera, T_w_c_last, config.patches)
                   for uv in start.uv_px]
    chosen = choose_points(start, n_max, (camera.width, camera.height),
                           np.array([a is not None for a in appearances], dtype=bool))
    coords = start.filter_coordinates(chosen)  # the chosen points, in that order
    capacity = CAMERA_DIM + 6 * config.map.max_features + 16
    state = FilterState(coords.x[:CAMERA_DIM], np.eye(CAMERA_DIM), capacity=capacity,
                        first_feature_id=first_feature_id)
    store = FeatureStore(state, delayed)
    row = CAMERA_DIM
    for i, kind in zip(chosen, coords.kinds, strict=True):
        appearance = appearances[i]
        assert appearance is not None
        k = kind.value
        store.add(kind, coords.x[row:row + k], np.zeros((k, CAMERA_DIM)), np.eye(k),
                  np.eye(k), appearance, start.uv_px[i], frame_no)
        row += k
    # P is the identity now (unit blocks, no cross terms): x -> x0 + L z sets P = L L^T
    state.apply_change_of_coordinates(coords.x, _square_root(coords.P))
    if not np.allclose(T_w_ref, np.eye(4)):
        store.change_frame(Sim3(1.0, T_w_ref[:3, :3], T_w_ref[:3, 3]))
    return store


def kinds_count(store: FeatureStore) -> tuple[int, int]:
    """(XYZ, inverse-depth) features in ``store`` (for the log line of a start)."""
    kinds = [store.kind(fid) for fid in store]
    n_xyz = sum(k is FeatureKind.XYZ for k in kinds)
    return n_xyz, len(kinds) - n_xyz
