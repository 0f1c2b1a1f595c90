"""``monoslam compare DATASET``: the EKF alone, EKF + iSAM2 and EKF + batch BA on the same
frames (the question of Strasdat, Montiel and Davison 2010, "Real-time monocular SLAM:
why filter?", asked on our own runs).

The front end runs once; its keyframes (``backend.keyframes`` policy) go to iSAM2 (one
update per keyframe, as live) and to batch Levenberg-Marquardt (once over all keyframes).
Each method is scored twice against the ground truth, Sim(3)-aligned:

- ``ate_rmse_m``: every frame. The EKF's own poses; for a backend, each frame's EKF pose
  corrected by the last optimised keyframe (``monoslam.backends.offline.corrected_poses``).
- ``ate_kf_rmse_m``: the keyframes only, the same stamps for all three methods.
- ``ate_interp_rmse_m`` / ``rpe_interp_trans_rmse_m`` (backends): every frame, with the
  keyframe corrections interpolated in time (offline only: it uses the next keyframe).

Time: ``frontend_ms_per_frame`` is the EKF's wall time per frame; ``backend_ms_total`` the
backend's (graph building, updates, optimisation); ``ms_per_frame`` their sum per frame,
the cost of the method. ``--sweep`` repeats this over feature budgets
(``frontend.map.target_measured``) and keyframe intervals (one keyframe every N frames),
the two axes of Strasdat et al.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
from monoslam.backends.config import BackendConfig, KeyframePolicyConfig
from monoslam.tools.config import Config, config_from_args
from monoslam.tools.dataset_args import add_dataset_arguments, find_target_file
from monoslam.tools.trajectory import Trajectory

NAME = "compare"
HELP = "EKF alone vs EKF + iSAM2 vs EKF + batch BA on one dataset: ATE, RPE, time"

METHODS = ("ekf", "isam2", "batch")
ALL_METHODS = ("ekf", "isam2", "batch", "fixed_lag")
log = logging.getLogger(__name__)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_dataset_arguments(parser)
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    parser.add_argument("--plot", metavar="OUT.png",
                        help="trajectories over the ground truth, accuracy vs computation")
    parser.add_argument("--sweep", action="store_true",
                        help="repeat over feature budgets and keyframe intervals")
    parser.add_argument("--methods", default="ekf,isam2,batch",
                        help="comma-separated subset of ekf,isam2,batch,fixed_lag")
    parser.add_argument("--budgets", default="15,25,40",
                        help="feature budgets of --sweep (frontend.map.target_measured)")
    parser.add_argument("--intervals", default="5,10,20",
                        help="keyframe intervals of --sweep, frames")


# ---------------------------------------------------------------------------- library
def _trajectory(stamps: np.ndarray, T_w_c: np.ndarray) -> Trajectory:
    return Trajectory.from_poses(np.asarray(stamps), np.asarray(T_w_c))


def _evaluate(gt: Trajectory | None, traj: Trajectory) -> dict[str, Any]:
    from monoslam.tools.evaluation import EvaluationError, evaluate

    out: dict[str, Any] = {"ate_rmse_m": None, "ate_percent_of_path": None,
                           "rpe_trans_rmse_m": None, "rpe_rot_rmse_deg": None, "scale": None}
    if gt is None or len(traj) < 3:
        return out
    try:
        res = evaluate(gt, traj, align="sim3")
    except EvaluationError as exc:
        log.warning("evaluation failed: %s", exc)
        return out
    out.update(ate_rmse_m=res.ate_rmse_m, ate_percent_of_path=res.ate_percent_of_path,
               rpe_trans_rmse_m=res.rpe_trans_rmse_m, rpe_rot_rmse_deg=res.rpe_rot_rmse_deg,
               scale=res.scale)
    return out


def compare_run(run: Any, groundtruth: Trajectory | None, backend: BackendConfig,
                methods: Sequence[str] = METHODS) -> dict[str, Any]:
    """Score the EKF and each backend on one finished front-end run.

    Args:
        run: a ``monoslam.tools.offline.OfflineRun`` (``estimates``, ``ms_per_frame``,
            ``camera``).
        groundtruth: metres, or None (then the ATE fields are None).
        backend: the ``backend`` section (noise, priors, keyframe policy).
        methods: any of ``ekf``, ``isam2``, ``batch``, ``fixed_lag``.
    Returns:
        {method: {ate_rmse_m, ms_per_frame, ...}, "_trajectories": {method: Trajectory}}.
    """
    from monoslam.backends.offline import corrected_poses, smooth_estimates

    estimates = [e for e in run.estimates if e.n_features_in_state > 0]
    if len(estimates) < 3:
        raise ValueError(f"the front end produced only {len(estimates)} started frames")
    n_frames = len(run.estimates)
    fe_ms = np.asarray(run.ms_per_frame, dtype=np.float64)
    fe_per_frame = float(fe_ms.mean()) if fe_ms.size else 0.0
    stamps = np.array([e.timestamp for e in estimates])
    T_ekf = np.stack([e.T_w_c for e in estimates])
    features = float(np.mean([e.n_features_in_state for e in estimates]))
    measured = float(np.mean([e.n_measured for e in estimates]))
    ekf_traj = _trajectory(stamps, T_ekf)
    result: dict[str, Any] = {}
    trajectories: dict[str, Trajectory] = {}
    kf_stamps: np.ndarray | None = None
    for method in methods:
        entry: dict[str, Any] = {
            "frames": n_frames, "features_mean": features, "measured_mean": measured,
            "frontend_ms_per_frame": fe_per_frame, "frontend_ms_total": float(fe_ms.sum()),
        }
        if method == "ekf":
            entry.update(_evaluate(groundtruth, ekf_traj))
            entry.update(backend_ms_total=0.0, ms_per_frame=fe_per_frame, keyframes=0)
            trajectories["ekf"] = ekf_traj
            result["ekf"] = entry
            continue
        smoothed = smooth_estimates(estimates, run.camera, backend, method)
        timing = smoothed.timing.summary()
        entry.update(_evaluate(groundtruth, _trajectory(
            stamps, corrected_poses(estimates, smoothed))))
        kf = _evaluate(groundtruth, _trajectory(smoothed.stamps_s, smoothed.T_w_c))
        interp = _evaluate(groundtruth, _trajectory(
            stamps, corrected_poses(estimates, smoothed, "interpolated")))
        entry.update(
            ate_kf_rmse_m=kf["ate_rmse_m"],
            ate_interp_rmse_m=interp["ate_rmse_m"],
            rpe_interp_trans_rmse_m=interp["rpe_trans_rmse_m"],
            keyframes=len(smoothed.keyframes),
            landmarks=int(timing["n_landmarks"]),
            backend_ms_total=timing["total_ms"],
            backend_cpu_s=timing["cpu_s"],
            backend_update_ms_median=timing["update_ms_median"],
            backend_update_ms_p99=timing["update_ms_p99"],
            backend_optimise_ms=timing["optimise_ms_total"],
            ms_per_frame=fe_per_frame + timing["total_ms"] / max(n_frames, 1),
            error=smoothed.error,
        )
        if smoothed.ok:
            trajectories[method] = _trajectory(stamps, corrected_poses(estimates, smoothed))
            if kf_stamps is None:
                kf_stamps = smoothed.stamps_s
        result[method] = entry
    if "ekf" in result and kf_stamps is not None:
        keep = np.isin(stamps, kf_stamps)
        result["ekf"]["ate_kf_rmse_m"] = _evaluate(
            groundtruth, _trajectory(stamps[keep], T_ekf[keep]))["ate_rmse_m"]
        result["ekf"]["keyframes"] = int(keep.sum())
    result["_trajectories"] = trajectories
    return result


def compare_dataset(path: str, config: Config, *, camera_path: str | None = None,
                    max_frames: int | None = None, fps: float | None = None,
                    target_path: Path | None = None,
                    seed: int = 0, sweep: bool = False,
                    budgets: Sequence[int] = (15, 25, 40),
                    intervals: Sequence[int] = (5, 10, 20),
                    methods: Sequence[str] = METHODS) -> dict[str, Any]:
    """Run the front end on ``path`` and compare the methods (see the module docstring).

    Returns a JSON-ready mapping: ``ekf``, ``isam2``, ``batch`` (each with at least
    ``ate_rmse_m`` and ``ms_per_frame``), ``dataset``, and with ``sweep`` a ``sweep`` list
    of {budget, interval, method, ate_rmse_m, ms_per_frame, ...}. Trajectories for plots
    are under the private key ``_trajectories`` (with ``_groundtruth``).
    """
    from monoslam.tools.datasets import open_dataset
    from monoslam.tools.offline import load_target, run_frontend

    dataset = open_dataset(path, camera_path=camera_path, max_frames=max_frames, fps=fps)
    target = load_target(target_path) if target_path else None
    progress = sys.stderr.isatty()
    run = run_frontend(dataset, config.frontend, target=target, seed=seed, progress=progress)
    if not run.estimates:
        raise ValueError("no frame was processed")
    gt = dataset.groundtruth
    out = compare_run(run, gt, config.backend, methods)
    out["dataset"] = str(path)
    out["started_from_target"] = target is not None
    out["_groundtruth"] = gt
    if sweep:
        rows: list[dict[str, Any]] = []
        for budget in budgets:
            fe = dataclasses.replace(config.frontend, map=dataclasses.replace(
                config.frontend.map, target_measured=int(budget)))
            run_b = run_frontend(open_dataset(path, camera_path=camera_path,
                                              max_frames=max_frames, fps=fps),
                                 fe, target=target, seed=seed, progress=progress)
            for interval in intervals:
                policy = KeyframePolicyConfig(
                    min_translation_m=0.0, min_rotation_deg=0.0, min_parallax_px=0.0,
                    max_turnover=0.0, min_frames_between=int(interval),
                    max_frames_between=int(interval),
                    min_observations=config.backend.keyframes.min_observations)
                be = dataclasses.replace(config.backend, keyframes=policy)
                try:
                    res = compare_run(run_b, gt, be, methods)
                except ValueError as exc:
                    log.warning("sweep budget %s interval %s: %s", budget, interval, exc)
                    continue
                for method in methods:
                    if method == "ekf" and interval != intervals[0]:
                        continue  # the EKF does not depend on the keyframe interval
                    m = res[method]
                    rows.append({"budget": int(budget), "interval": int(interval),
                                 "method": method, "ate_rmse_m": m["ate_rmse_m"],
                                 "ms_per_frame": m["ms_per_frame"],
                                 "keyframes": m["keyframes"],
                                 "features_mean": m["features_mean"]})
        out["sweep"] = rows
    return out


def _fmt(v: Any, spec: str) -> str:
    return "n/a" if v is None else format(v, spec)


def format_table(result: dict[str, Any]) -> str:
    """The markdown table of one comparison (and of the sweep, when present)."""
    lines = [
        "| method | ATE RMSE [m] | ATE [% path] | ATE keyframes [m] | ATE interp. [m] "
        "| RPE [m/frame] | RPE interp. [m/frame] "
        "| RPE [deg/frame] | front end [ms/frame] | backend total [ms] "
        "| backend update per keyframe median / p99 [ms] | total [ms/frame] "
        "| features | keyframes |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for method in (m for m in result if not m.startswith("_") and isinstance(result[m], dict)):
        r = result[method]
        if "ms_per_frame" not in r:
            continue
        upd = ("-" if method == "ekf" else
               f"{_fmt(r.get('backend_update_ms_median'), '.1f')} / "
               f"{_fmt(r.get('backend_update_ms_p99'), '.1f')}")
        lines.append(
            f"| {method} | {_fmt(r['ate_rmse_m'], '.4f')} | "
            f"{_fmt(r['ate_percent_of_path'], '.2f')} | {_fmt(r.get('ate_kf_rmse_m'), '.4f')} | "
            f"{_fmt(r.get('ate_interp_rmse_m'), '.4f')} | {_fmt(r['rpe_trans_rmse_m'], '.4f')} | "
            f"{_fmt(r.get('rpe_interp_trans_rmse_m'), '.4f')} | "
            f"{_fmt(r['rpe_rot_rmse_deg'], '.3f')} | "
            f"{r['frontend_ms_per_frame']:.2f} | {r['backend_ms_total']:.0f} | {upd} | "
            f"{r['ms_per_frame']:.2f} | {r['features_mean']:.1f} | {r['keyframes']} |"
        )
        if r.get("error"):
            first = " ".join(str(r["error"]).split())[:160]
            lines.append(f"|  | {method} failed: {first} |||||||||||||")
    if result.get("sweep"):
        lines += ["", "| budget | keyframe every N | method | ATE RMSE [m] | total [ms/frame] "
                  "| keyframes |", "|---|---|---|---|---|---|"]
        for row in result["sweep"]:
            lines.append(f"| {row['budget']} | {row['interval']} | {row['method']} | "
                         f"{_fmt(row['ate_rmse_m'], '.4f')} | {row['ms_per_frame']:.2f} | "
                         f"{row['keyframes']} |")
    return "\n".join(lines)


def plot_compare(result: dict[str, Any], out_png: str | Path, title: str = "") -> Path:
    """Left: top view of the Sim(3)-aligned trajectories over the ground truth. Right: ATE
    against computation per frame, one point per method, and with a sweep each setting
    (labelled budget f / keyframe interval) with each method's Pareto front."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure
    from monoslam.tools.evaluation import EvaluationError, evaluate
    from monoslam.tools.plots import choose_top_plane

    gt: Trajectory | None = result.get("_groundtruth")
    trajs: dict[str, Trajectory] = result.get("_trajectories", {})
    fig = Figure(figsize=(13, 6), dpi=100)
    FigureCanvasAgg(fig)
    ax_t = fig.add_subplot(1, 2, 1)
    ax_c = fig.add_subplot(1, 2, 2)
    ref = gt if gt is not None else next(iter(trajs.values()), None)
    if ref is not None:
        a, b = choose_top_plane(ref.positions_w, ref.rotations())
        if gt is not None:
            ax_t.plot(gt.positions_w[:, a], gt.positions_w[:, b], "k--", lw=1.2,
                      label="ground truth")
        for name, traj in trajs.items():
            shown = traj
            if gt is not None:
                try:
                    shown = evaluate(gt, traj, align="sim3").alignment.apply(traj)
                except EvaluationError:
                    continue
            ax_t.plot(shown.positions_w[:, a], shown.positions_w[:, b], lw=1.0, label=name)
        ax_t.set_xlabel(f"{'xyz'[a]} [m]")
        ax_t.set_ylabel(f"{'xyz'[b]} [m]")
        ax_t.set_aspect("equal", adjustable="datalim")
    ax_t.grid(True, alpha=0.3)
    if ax_t.lines:
        ax_t.legend(fontsize=8)
    ax_t.set_title("trajectories, Sim(3)-aligned (top view)")
    colours = {"ekf": "C0", "isam2": "C1", "batch": "C2", "fixed_lag": "C3"}
    shown_methods = [m for m in ALL_METHODS if isinstance(result.get(m), dict)]
    for method in shown_methods:
        r = result.get(method)
        if isinstance(r, dict) and r.get("ate_rmse_m") is not None:
            ax_c.plot(r["ms_per_frame"], r["ate_rmse_m"], "o", ms=9,
                      color=colours.get(method), label=f"{method} (default run)")
    for method in shown_methods:
        rows = [x for x in result.get("sweep", []) if x["method"] == method
                and x["ate_rmse_m"] is not None]
        if rows:
            rows.sort(key=lambda x: x["ms_per_frame"])
            ax_c.plot([x["ms_per_frame"] for x in rows], [x["ate_rmse_m"] for x in rows],
                      "s", ms=4, alpha=0.6, color=colours.get(method),
                      label=f"{method} (sweep)")
            front, best = [], float("inf")  # Pareto front: best accuracy per time spent
            for x in rows:
                if x["ate_rmse_m"] < best:
                    best = x["ate_rmse_m"]
                    front.append(x)
            ax_c.plot([x["ms_per_frame"] for x in front], [x["ate_rmse_m"] for x in front],
                      "-", lw=1.0, color=colours.get(method))
            for x in rows:
                ax_c.annotate(f"{x['budget']}f/{x['interval']}", (x["ms_per_frame"],
                              x["ate_rmse_m"]), fontsize=6, alpha=0.7)
    if not ax_c.lines:
        ax_c.text(0.5, 0.5, "no ground truth: no accuracy to plot", ha="center",
                  transform=ax_c.transAxes)
    ax_c.set_xlabel("computation [ms per frame]: front end + backend")
    ax_c.set_ylabel("ATE RMSE, Sim(3) [m]")
    if ax_c.lines:
        ax_c.set_yscale("log")
        ax_c.legend(fontsize=8)
    ax_c.grid(True, alpha=0.3, which="both")
    ax_c.set_title("accuracy against computation")
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    out = Path(out_png)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out)
    return out


def public(result: dict[str, Any]) -> dict[str, Any]:
    """The JSON form: private keys (trajectories) left out."""
    return {k: v for k, v in result.items() if not k.startswith("_")}


# ---------------------------------------------------------------------------- command
def _ints(text: str, flag: str) -> tuple[int, ...]:
    try:
        values = tuple(int(v) for v in text.split(",") if v.strip())
    except ValueError as exc:
        raise ValueError(f"{flag}: expected comma-separated integers, got {text!r}") from exc
    if not values or min(values) < 1:
        raise ValueError(f"{flag}: expected positive integers, got {text!r}")
    return values


def run(args: argparse.Namespace) -> int:
    config = config_from_args(args)
    if config is None:
        return 0
    methods = tuple(m.strip() for m in args.methods.split(",") if m.strip())
    unknown = sorted(set(methods) - set(ALL_METHODS))
    if unknown or not methods:
        raise ValueError(f"--methods: {unknown or args.methods!r} not in {list(ALL_METHODS)}")
    result = compare_dataset(
        args.dataset, config, camera_path=args.camera, max_frames=args.max_frames,
        fps=args.fps,
        target_path=find_target_file(args), seed=args.seed, sweep=args.sweep,
        budgets=_ints(args.budgets, "--budgets"),
        intervals=_ints(args.intervals, "--intervals"), methods=methods)
    if args.plot:
        plot_compare(result, args.plot, title=f"monoslam compare {args.dataset}")
    if args.json:
        print(json.dumps(public(result), indent=2))
    else:
        print(format_table(result))
    return 0
