"""Smooth a finished front-end run offline: keyframes, one backend, a corrected trajectory.

:func:`smooth_estimates` runs the keyframe policy over the estimates, feeds an optimiser
(iSAM2: one update per keyframe, as live; batch: LM once over all keyframes, the offline
reference) and times it. :func:`corrected_poses` gives every frame a pose: the optimised
pose of the last keyframe at or before it composed with the EKF's motion since that
keyframe, ``T_opt_k inv(T_ekf_k) T_ekf_t``. That is how the backend corrects the front end
here: on the output trajectory, causally, at no cost to the filter (the EKF state itself is
not changed: its map and covariance would no longer be consistent with a pose reset).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
from monoslam.filters.camera import CameraModel
from monoslam.filters.estimate import Estimate

from .config import BackendConfig
from .graph import BackendError
from .interface import BackendTiming
from .keyframes import Keyframe, select_keyframes


@dataclass(frozen=True)
class SmoothingRun:
    """One backend's result over a sequence.

    Attributes:
        kind: ``isam2``, ``batch`` or ``fixed_lag``.
        keyframes: the keyframes it was given.
        frame_indices, stamps_s: (K,) of the keyframes with an optimised pose.
        T_w_c: (K, 4, 4) optimised poses.
        landmarks: {feature_id: p_w}.
        timing: the backend's timing.
        error: a BackendError message when the optimiser failed (poses then empty).
    """

    kind: str
    keyframes: tuple[Keyframe, ...]
    frame_indices: np.ndarray
    stamps_s: np.ndarray
    T_w_c: np.ndarray
    landmarks: dict[int, np.ndarray] = field(default_factory=dict)
    timing: BackendTiming = field(default_factory=BackendTiming)
    error: str | None = None

    @property
    def ok(self) -> bool:
        return self.error is None and len(self.frame_indices) > 0


def smooth_keyframes(keyframes: Sequence[Keyframe], camera: CameraModel,
                     config: BackendConfig, kind: str) -> SmoothingRun:
    from .factory import make_backend

    backend = make_backend(camera, config, kind)
    error = None
    try:
        for kf in keyframes:
            backend.add_keyframe(kf)
        backend.optimise()
    except BackendError as exc:
        error = str(exc)
    poses = backend.keyframe_poses() if error is None else {}
    stamps = {kf.frame_index: kf.timestamp for kf in keyframes}
    idx = np.array(sorted(poses), dtype=int)
    return SmoothingRun(
        kind=kind,
        keyframes=tuple(keyframes),
        frame_indices=idx,
        stamps_s=np.array([stamps[int(i)] for i in idx]),
        T_w_c=np.stack([poses[int(i)] for i in idx]) if idx.size else np.zeros((0, 4, 4)),
        landmarks=backend.landmarks() if error is None else {},
        timing=backend.timing(),
        error=error,
    )


def smooth_estimates(estimates: Sequence[Estimate], camera: CameraModel,
                     config: BackendConfig, kind: str) -> SmoothingRun:
    """Select keyframes with ``config.keyframes`` and smooth them with ``kind``."""
    keyframes = select_keyframes(list(estimates), config.keyframes)
    return smooth_keyframes(keyframes, camera, config, kind)


def corrected_poses(estimates: Sequence[Estimate], run: SmoothingRun) -> np.ndarray:
    """(N, 4, 4) per-frame poses corrected by the optimised keyframes (module docstring).
    Frames before the first keyframe, and every frame when the run failed, keep the EKF
    pose."""
    T_ekf = {kf.frame_index: kf.T_w_c for kf in run.keyframes}
    opt = dict(zip(run.frame_indices.tolist(), run.T_w_c))
    out = np.empty((len(estimates), 4, 4))
    correction = np.eye(4)
    for n, est in enumerate(estimates):
        k = int(est.frame_index)
        if k in opt and k in T_ekf:
            correction = opt[k] @ np.linalg.inv(T_ekf[k])
        out[n] = correction @ np.asarray(est.T_w_c)
    return out
