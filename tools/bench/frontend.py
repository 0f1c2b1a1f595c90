"""Front-end speed benchmark on a rendered synthetic sequence.

Frames are rendered before timing starts, so only ``Frontend.process`` is measured. All
variants run in the same process one after the other; compare them as ratios, since these
machines are noisy.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
from typing import Any

import numpy as np
from monoslam.filters.config import FrontendConfig
from monoslam.tools.config import add_config_arguments, config_from_args
from monoslam.tools.io.dataset_base import InMemorySequence
from monoslam.tools.offline import OfflineRun, run_frontend

STAGES = ("predict", "search", "update", "map", "output", "total", "cpu")


def rendered_sequence(
    frames: int, width: int, height: int, motion: str = "smooth", seed: int = 1
) -> InMemorySequence:
    """Render a ``monoslam synth`` sequence into memory."""
    from monoslam.tools.io.synth import SynthOptions, generate

    seq = generate(SynthOptions(width=width, height=height, frames=frames, motion=motion,
                                seed=seed))
    return InMemorySequence.from_rendered(seq)


def with_feature_budget(
    config: FrontendConfig, n_features: int, image_area_px: int = 640 * 480
) -> FrontendConfig:
    """The config with the state filled to ``n_features`` features (new ones are added
    while fewer than that are measured, so the state fills up); how many are measured
    per frame stays bounded by ``max_searched_per_frame``. Detection boxes shrink so that
    the image holds twice that many free boxes (with 60 px boxes a 640x480 image runs out
    of feature-free boxes near 160 features)."""
    map_cfg = dataclasses.replace(config.map, max_features=n_features,
                                  target_measured=n_features,
                                  max_new_per_frame=max(config.map.max_new_per_frame,
                                                        n_features // 4))
    box = int(min(config.detection.box_size_px,
                  max(16.0, math.sqrt(image_area_px / (2.0 * n_features)))))
    detection = dataclasses.replace(config.detection, box_size_px=box,
                                    min_distance_px=min(config.detection.min_distance_px,
                                                        box / 2))
    return dataclasses.replace(config, map=map_cfg, detection=detection)


def run_stats(run: OfflineRun) -> dict[str, float]:
    """Median/p99 ms per stage, features, fps of one run (warm-up frames excluded)."""
    skip = min(10, len(run.estimates) // 5)
    est = run.estimates[skip:]
    stages = run.stage_ms()
    out: dict[str, float] = {}
    for name in STAGES:
        values = stages.get(name, np.zeros(len(run.estimates)))[skip:]
        out[f"{name}_median_ms"] = float(np.median(values))
        out[f"{name}_p99_ms"] = float(np.percentile(values, 99))
    out["features_in_state"] = float(np.mean([e.n_features_in_state for e in est]))
    out["features_measured"] = float(np.mean([e.n_measured for e in est]))
    out["fps"] = 1e3 / float(np.mean(run.ms_per_frame[skip:]))
    return out


def cost_by_state_size(runs: list[OfflineRun], bin_features: int = 20) -> list[dict[str, float]]:
    """Cost versus state size: the frames of ``runs`` that had a map (warm-up excluded, as
    in :func:`run_stats`) pooled and binned by how many features the state held,
    ``bin_features`` wide. Per bin: frames, features in state and measured (means), median
    and p99 of the front end's total ms, fps. A filter whose cost is flat in the map shows
    the same ms in every bin at the same measured count; the covariance update (n^2 in the
    state) shows as growth."""
    if bin_features < 1:
        raise ValueError(f"bin_features must be >= 1, got {bin_features}")
    cols: list[np.ndarray] = []
    for run in runs:
        skip = min(10, len(run.estimates) // 5)
        est = run.estimates[skip:]
        total = run.stage_ms().get("total", np.zeros(len(run.estimates)))[skip:]
        cols.append(np.array([[e.n_features_in_state, e.n_measured, t, w] for e, t, w
                              in zip(est, total, run.ms_per_frame[skip:])],
                             dtype=np.float64).reshape(-1, 4))
    frames = np.concatenate(cols) if cols else np.zeros((0, 4))
    frames = frames[frames[:, 0] > 0]  # frames before a map (waiting for a start)
    bins = np.floor(frames[:, 0] / bin_features).astype(int)
    rows = []
    for b in np.unique(bins):
        n_f, n_m, t_ms, wall_ms = frames[bins == b].T
        rows.append({
            "features_low": float(b * bin_features),
            "features_high": float((b + 1) * bin_features - 1),
            "frames": float(n_f.size),
            "features_in_state": float(n_f.mean()),
            "features_measured": float(n_m.mean()),
            "total_median_ms": float(np.median(t_ms)),
            "total_p99_ms": float(np.percentile(t_ms, 99)),
            "fps": 1e3 / float(np.mean(wall_ms)),
        })
    return rows


def bench_frontend(
    config: FrontendConfig,
    budgets: tuple[int, ...] = (25, 50, 100, 200),
    frames: int = 150,
    width: int = 640,
    height: int = 480,
    progress: bool = True,
) -> dict[str, Any]:
    """Run the default configuration, each feature budget and the configured bound on the
    number of features (``map.max_features``) on the same frames; the budget runs' frames
    also make the cost-versus-state-size table (:func:`cost_by_state_size`)."""
    seq = rendered_sequence(frames, width, height)
    result: dict[str, Any] = {"frames": frames, "size": f"{width}x{height}"}
    result["default"] = run_stats(run_frontend(seq, config, progress=progress))
    bound = config.map.max_features
    runs: dict[int, OfflineRun] = {}
    for n in dict.fromkeys((*budgets, bound)):  # the bound once, after the budgets
        runs[n] = run_frontend(seq, with_feature_budget(config, n, width * height),
                               progress=progress)
    result["budgets"] = {n: run_stats(runs[n]) for n in budgets}
    result["bound"] = {"features": bound, **run_stats(runs[bound])}
    result["state_size"] = cost_by_state_size(list(runs.values()))
    return result


def _row(label: str, s: dict[str, Any]) -> str:
    return (f"| {label} | {s['features_in_state']:.1f} | {s['features_measured']:.1f} | "
            f"{s['total_median_ms']:.2f} | {s['total_p99_ms']:.2f} | {s['fps']:.1f} |")


def stage_table(rows: list[tuple[str, dict[str, Any]]]) -> list[str]:
    """Markdown lines: the median ms of each stage (``timing_ms``) per feature budget,
    where the front end's time goes as the map grows; the stages each row has (none:
    no table)."""
    stages = [s for s in STAGES if rows and all(f"{s}_median_ms" in r for _, r in rows)]
    if not stages:
        return []
    return [
        "",
        "median ms per stage by feature budget (wall; cpu: the front end's thread)",
        "",
        "| feature budget | " + " | ".join(stages) + " |",
        "|---|" + "---|" * len(stages),
        *(f"| {label} | " + " | ".join(f"{r[f'{s}_median_ms']:.2f}" for s in stages) + " |"
          for label, r in rows),
    ]


def format_bench(result: dict[str, Any], detail: bool = True) -> str:
    """Markdown tables of a :func:`bench_frontend` result (results saved before the bound
    row and the state-size table existed print without them): the stages of the default
    run and the feature budgets; with ``detail`` also the budgets' CPU times, their
    stages and the cost against state size."""
    d = result["default"]
    lines = [
        f"front end on {result['frames']} synthetic frames, {result['size']}, BLAS 1 thread",
        "",
        "| stage | median ms | p99 ms |",
        "|---|---|---|",
    ]
    lines += [f"| {s} | {d[f'{s}_median_ms']:.2f} | {d[f'{s}_p99_ms']:.2f} |" for s in STAGES
              if f"{s}_median_ms" in d]  # results saved before "cpu" existed lack it
    lines += [
        "",
        f"features in state {d['features_in_state']:.1f}, measured per frame "
        f"{d['features_measured']:.1f}, {d['fps']:.1f} fps",
        "",
        "| feature budget | in state | measured | median ms | p99 ms | fps |",
        "|---|---|---|---|---|---|",
    ]
    budget_rows = [(str(n), s) for n, s in result["budgets"].items()]
    if "bound" in result:
        budget_rows.append((f"{result['bound']['features']} (bound)", result["bound"]))
    lines += [_row(label, s) for label, s in budget_rows]
    if not detail:
        return "\n".join(lines)
    if all("cpu_median_ms" in s for _, s in budget_rows):
        lines += [
            "",
            "CPU time of the front end's thread per frame (less inflated by other processes' "
            "load than the wall times above)",
            "",
            "| feature budget | cpu median ms | cpu p99 ms |",
            "|---|---|---|",
        ]
        lines += [f"| {label} | {s['cpu_median_ms']:.2f} | {s['cpu_p99_ms']:.2f} |"
                  for label, s in budget_rows]
    lines += stage_table(budget_rows)
    if result.get("state_size"):
        lines += [
            "",
            "cost versus state size (frames of the budget runs, binned by features in state)",
            "",
            "| features in state | frames | mean in state | measured | median ms | p99 ms "
            "| fps |",
            "|---|---|---|---|---|---|---|",
        ]
        lines += [
            f"| {r['features_low']:.0f}-{r['features_high']:.0f} | {r['frames']:.0f} | "
            f"{r['features_in_state']:.1f} | {r['features_measured']:.1f} | "
            f"{r['total_median_ms']:.2f} | {r['total_p99_ms']:.2f} | {r['fps']:.1f} |"
            for r in result["state_size"]
        ]
    return "\n".join(lines)


# ---------------------------------------------------------------- command line
NAME = "frontend"  # a subcommand of ``monoslam bench``
HELP = "ms per frame by stage and by feature budget"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_config_arguments(parser)
    parser.add_argument("--frames", type=int, default=150, help="synthetic frames")
    parser.add_argument("--size", default="640x480", help="image size WxH")
    parser.add_argument("--budgets", default="25,50,100,200",
                        help="comma-separated feature budgets for the scaling table (the "
                             "bound map.max_features is always run too)")
    parser.add_argument("--noise", type=float, default=3.0,
                        help="pixel noise std of the consistency run")
    parser.add_argument("--json", action="store_true", help="print JSON")


def size_and_budgets(args: argparse.Namespace) -> tuple[int, int, tuple[int, ...]]:
    """``--size WxH`` and ``--budgets N,N,...`` of the synthetic benches."""
    try:
        width, height = (int(v) for v in args.size.lower().split("x"))
        budgets = tuple(int(v) for v in args.budgets.split(",") if v)
    except ValueError as exc:
        raise ValueError(f"--size WxH and --budgets N,N,...: {exc}") from exc
    return width, height, budgets


def run(args: argparse.Namespace) -> int:
    config = config_from_args(args)
    if config is None:
        return 0
    width, height, budgets = size_and_budgets(args)
    result = bench_frontend(config.frontend, budgets, args.frames, width, height,
                            progress=sys.stderr.isatty())
    print(json.dumps(result, indent=2) if args.json else format_bench(result))
    return 0
