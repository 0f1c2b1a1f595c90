"""Camera consistency of the whole front end: NEES of the pose against rendered truth.

A monocular run is only comparable to ground truth in a metric, gauge-fixed frame, so the
sequence starts from the known chessboard target (PnP, metric scale, world gauge). Per
frame the 6-dof error (delta_r_w, delta_theta_w) is weighed by the front end's own
``pose_cov_w``: NEES = e^T P^-1 e, chi2 with 6 dof for a consistent filter (mean 6, 95 %
interval of the mean over N frames about 6 +- 1.96 sqrt(12 / N)).

That interval treats the N frames of one run as independent, which they are not: the pose
error of a run is a slow drift, and one run's mean NEES scatters by x5-x10 between
sequence seeds (measured: 0.05-0.12 with the defaults, 0.9-16.8 with
``noise.adaptive_pixel``). :func:`monte_carlo_nees` runs several seeds and applies the
textbook test instead (Bar-Shalom, Li, Kirubarajan 2001, sec. 5.4.2): at each frame the
average NEES over M runs, chi2 with 6M dof divided by M, against its two-sided 95 % bounds.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from monoslam.filters.config import FrontendConfig
from monoslam.filters.gating import chi2_quantile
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
    """Mean and median 6-dof, position and rotation NEES of one rendered target run
    (``nees_per_frame``: the 6-dof values of the estimates after the first ``skip``, and
    ``frame_index_per_frame`` their frame indices; a frame the front end skipped has
    none)."""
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
    full: list[float] = []
    pos: list[float] = []
    rot: list[float] = []
    index: list[int] = []
    for est in run.estimates[skip:]:
        index.append(int(est.frame_index))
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
        "nees_per_frame": full,
        "frame_index_per_frame": index,
    }


def check_seeds(seeds: tuple[int, ...]) -> None:
    """ValueError unless ``seeds`` is non-empty and has no repeats: the chi2(6M) / M
    bounds of :func:`monte_carlo_nees` hold for M independent runs, and two runs of one
    seed are the same run."""
    if not seeds:
        raise ValueError("seeds: need at least one seed")
    repeated = sorted({s for s in seeds if seeds.count(s) > 1})
    if repeated:
        raise ValueError(f"seeds: {', '.join(map(str, repeated))} given more than once "
                         "(identical runs are not independent samples of the NEES)")


def monte_carlo_nees(config: FrontendConfig, seeds: tuple[int, ...], **kwargs: Any
                     ) -> dict[str, Any]:
    """:func:`camera_nees` over the distinct sequence ``seeds`` and the average NEES
    (ANEES) per frame over the runs, with the fraction of frames inside its 95 % bounds
    [chi2_{6M}(0.025), chi2_{6M}(0.975)] / M (M runs; about 0.95 for a consistent filter).
    The runs are lined up by frame index, over the frames every run estimated
    (``frames``; ``frames_per_run`` gives each run's count, ``frame_indices`` the frames
    used). ``kwargs`` go to :func:`camera_nees`."""
    check_seeds(seeds)
    runs = [camera_nees(config, seed=s, **kwargs) for s in seeds]
    common = sorted(set.intersection(*(set(r["frame_index_per_frame"]) for r in runs)))
    if not common:
        raise ValueError("the runs have no estimated frame in common")
    m = len(runs)
    anees = np.mean([[dict(zip(r["frame_index_per_frame"], r["nees_per_frame"],
                               strict=True))[k] for k in common] for r in runs], axis=0)
    lo, hi = chi2_quantile(0.025, 6 * m) / m, chi2_quantile(0.975, 6 * m) / m
    return {
        "seeds": list(seeds), "frames": len(common),
        "frames_per_run": [len(r["nees_per_frame"]) for r in runs],
        "frame_indices": common,
        "nees_mean_per_run": [r["nees_mean"] for r in runs],
        "anees_mean": float(np.mean(anees)),
        "anees_95_bounds_per_frame": [lo, hi],
        "fraction_of_frames_inside": float(np.mean((anees >= lo) & (anees <= hi))),
        "fraction_below": float(np.mean(anees < lo)),
        "fraction_above": float(np.mean(anees > hi)),
        "anees_per_frame": anees.tolist(),
    }


def format_monte_carlo(result: dict[str, Any]) -> str:
    """One paragraph of a :func:`monte_carlo_nees` result: the seeds, the frames every run
    estimated (of each run's count), each run's mean NEES, the ANEES and how many frames
    it has inside, below and above its 95 % bounds."""
    lo, hi = result["anees_95_bounds_per_frame"]
    per_run = ", ".join(f"{v:.2f}" for v in result["nees_mean_per_run"])
    counts = ", ".join(map(str, result["frames_per_run"]))
    return (
        f"camera NEES over {len(result['seeds'])} rendered runs (seeds "
        f"{', '.join(map(str, result['seeds']))}; lined up by frame index over the "
        f"{result['frames']} frames estimated in every run, of {counts}): mean per "
        f"run {per_run}; average over the runs per frame (ANEES) {result['anees_mean']:.2f}, "
        f"inside its 95 % bounds [{lo:.2f}, {hi:.2f}] on "
        f"{100 * result['fraction_of_frames_inside']:.0f} % of the frames (consistent: ~95 %; "
        f"below on {100 * result['fraction_below']:.0f} %, above on "
        f"{100 * result['fraction_above']:.0f} %)"
    )


def format_nees(result: dict[str, Any]) -> str:
    """One paragraph of a :func:`camera_nees` result against its (one-run) bounds."""
    lo, hi = result["chi2_95_bounds_of_mean"]
    return (
        f"camera NEES over {result['frames']} frames (target start, pixel noise "
        f"{result['noise_sigma']:g}): mean {result['nees_mean']:.2f} (median "
        f"{result['nees_median']:.2f}; position {result['nees_position_mean']:.2f}, rotation "
        f"{result['nees_rotation_mean']:.2f}); consistent would be within [{lo:.2f}, {hi:.2f}]"
    )
