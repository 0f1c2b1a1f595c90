"""Camera consistency of the whole front end: NEES of the pose against rendered truth.

A monocular run is only comparable to ground truth in a metric, gauge-fixed frame, so the
sequence starts from the known chessboard target (PnP, metric scale, world gauge). Per
frame the 6-dof error (delta_r_w, delta_theta_w) is weighed by the front end's own
``pose_cov_w``: NEES = e^T P^-1 e, chi2 with 6 dof for a consistent filter (mean 6, 95 %
interval of the mean over N frames about 6 +- 1.96 sqrt(12 / N)).
"""

from __future__ import annotations

from typing import Any

import numpy as np
from monoslam.filters.config import FrontendConfig
from monoslam.filters.geometry import quat_to_rotvec, rotmat_to_quat
from monoslam.filters.target import TargetSpec
from monoslam.tools.bench_frontend import InMemorySequence
from monoslam.tools.io.dataset_base import Frame
from monoslam.tools.offline import run_frontend


def camera_nees(
    config: FrontendConfig,
    *,
    noise_sigma: float = 3.0,
    frames: int = 200,
    width: int = 320,
    height: int = 240,
    seed: int = 3,
    skip: int = 10,
) -> dict[str, Any]:
    """Mean and median 6-dof, position and rotation NEES of one rendered target run."""
    from monoslam.tools.io.synth import SynthOptions, generate

    seq = generate(SynthOptions(width=width, height=height, frames=frames, seed=seed,
                                target=True, noise_sigma=noise_sigma))
    assert seq.target is not None
    data = InMemorySequence(seq.camera, seq.groundtruth, [
        Frame(i, float(t), g, None, f"synth:{i}") for i, (t, g) in enumerate(seq.frames())
    ])
    run = run_frontend(data, config, target=TargetSpec.from_mapping(seq.target.to_mapping()),
                       progress=False)
    truth = seq.groundtruth.poses()
    full, pos, rot = [], [], []
    for est in run.estimates[skip:]:
        T_true = truth[est.frame_index]
        d_r = est.T_w_c[:3, 3] - T_true[:3, 3]
        d_theta = quat_to_rotvec(rotmat_to_quat(est.T_w_c[:3, :3] @ T_true[:3, :3].T))
        err = np.r_[d_r, d_theta]
        P = est.pose_cov_w
        full.append(float(err @ np.linalg.solve(P, err)))
        pos.append(float(d_r @ np.linalg.solve(P[:3, :3], d_r)))
        rot.append(float(d_theta @ np.linalg.solve(P[3:, 3:], d_theta)))
    n = len(full)
    half = 1.96 * np.sqrt(12.0 / n)
    return {
        "frames": n, "noise_sigma": noise_sigma,
        "nees_mean": float(np.mean(full)), "nees_median": float(np.median(full)),
        "nees_position_mean": float(np.mean(pos)), "nees_rotation_mean": float(np.mean(rot)),
        "chi2_95_bounds_of_mean": [6.0 - half, 6.0 + half],
    }


def format_nees(result: dict[str, Any]) -> str:
    lo, hi = result["chi2_95_bounds_of_mean"]
    return (
        f"camera NEES over {result['frames']} frames (target start, pixel noise "
        f"{result['noise_sigma']:g}): mean {result['nees_mean']:.2f} (median "
        f"{result['nees_median']:.2f}; position {result['nees_position_mean']:.2f}, rotation "
        f"{result['nees_rotation_mean']:.2f}); consistent would be within [{lo:.2f}, {hi:.2f}]"
    )
