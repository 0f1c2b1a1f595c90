"""The ``monoslam compare --plot`` figure: trajectories over the ground truth (cropped to
the run's time span), accuracy against computation, and each method's position error over
time (matplotlib, Agg)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from monoslam.service.trajectory import Trajectory
from monoslam.tools.compare import ALL_METHODS


def plot_compare(result: dict[str, Any], out_png: str | Path, title: str = "") -> Path:
    """Top left: top view of the Sim(3)-aligned trajectories over the ground truth within
    their time span. Top right: ATE against computation per frame, one point per method,
    and with a sweep each setting (labelled budget f / keyframe interval) with each
    method's Pareto front. Bottom, with ground truth: each method's position error over
    time (where methods overlap in the top view, they part here)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure
    from monoslam.tools.io.evaluation import EvaluationError, evaluate
    from monoslam.tools.io.plots import (
        choose_top_plane,
        groundtruth_in_span,
        plot_errors_over_time,
    )

    gt: Trajectory | None = result.get("_groundtruth")
    trajs: dict[str, Trajectory] = result.get("_trajectories", {})
    aligned: dict[str, Trajectory] = {}
    for name, traj in trajs.items():
        if gt is None:
            aligned[name] = traj
            continue
        try:
            aligned[name] = evaluate(gt, traj, align="sim3").alignment.apply(traj)
        except EvaluationError:
            continue
    if gt is not None:
        gt = groundtruth_in_span(gt, aligned)
    fig = Figure(figsize=(13, 10 if gt is not None else 6), dpi=100)
    FigureCanvasAgg(fig)
    grid = fig.add_gridspec(2 if gt is not None else 1, 2,
                            height_ratios=(2.2, 1) if gt is not None else None)
    ax_t = fig.add_subplot(grid[0, 0])
    ax_c = fig.add_subplot(grid[0, 1])
    ref = gt if gt is not None else next(iter(trajs.values()), None)
    if ref is not None:
        a, b = choose_top_plane(ref.positions_w, ref.rotations())
        if gt is not None:
            ax_t.plot(gt.positions_w[:, a], gt.positions_w[:, b], "k--", lw=1.2,
                      label="ground truth")
        for name, shown in aligned.items():
            ax_t.plot(shown.positions_w[:, a], shown.positions_w[:, b], lw=1.0, label=name)
        ax_t.set_xlabel(f"{'xyz'[a]} [m]")
        ax_t.set_ylabel(f"{'xyz'[b]} [m]")
        ax_t.set_aspect("equal", adjustable="datalim")
    ax_t.grid(True, alpha=0.3)
    if ax_t.lines:
        ax_t.legend(fontsize=8)
    ax_t.set_title("trajectories, Sim(3)-aligned (top view)")
    colours = {"ekf": "C0", "isam2": "C1", "batch": "C2", "fixed_lag": "C3", "loop": "C4",
               "map_ba": "C5", "live_optimised": "C6", "live_isam2": "C7"}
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
    if gt is not None:
        ax_e = fig.add_subplot(grid[1, :])
        plot_errors_over_time(ax_e, gt, aligned, max_dt_s=0.02)
        ax_e.set_title("position error over time, Sim(3)-aligned")
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    out = Path(out_png)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out)
    return out


