"""Benchmarks of the keyframe map behind ``monoslam bench keyframe-map``.

- ``bench_query``: a map of up to K keyframes built from a dataset's frames at their
  ground-truth poses (evenly spaced frames, no EKF), then ``relocalise`` timed on frames
  between the keyframes: query ms (median, p99; wall and CPU time of the process, since
  the machines are shared), how many were relocalised and their position error against
  the truth.
- ``bench_live``: the front end's ms per frame over a dataset with the map off, inline (in
  the front end's thread) and in its worker process, in one invocation (ratios matter:
  the machine is shared).
- ``bench_saved_map``: a run that saves its map, then a run that loads it; the second run's
  ATE in the saved map's frame.
"""

from __future__ import annotations

import dataclasses
import time
from typing import Any

import numpy as np
from monoslam.backends.keyframe_map import KeyframeInput
from monoslam.backends.map_config import KeyframeMapConfig
from monoslam.tools.config import Config


def dataset_frames(dataset: Any) -> list[Any]:
    """Every frame of a dataset, decoded once (cached on the dataset object)."""
    cached = getattr(dataset, "_bench_frames", None)
    if cached is None:
        cached = list(dataset)
        dataset._bench_frames = cached
    return list(cached)


def bench_query(config: KeyframeMapConfig, dataset_path: str, keyframes: int = 200,
                queries: int = 50, max_frames: int | None = None) -> dict[str, Any]:
    from monoslam.backends.map_engine import MapEngine
    from monoslam.tools.io.datasets import open_dataset

    dataset = open_dataset(dataset_path, max_frames=max_frames)
    gt = dataset.groundtruth
    if gt is None:
        raise ValueError(f"{dataset_path}: the query benchmark needs ground truth")
    stamps = np.array([f.timestamp_s for f in dataset_frames(dataset)])
    near = np.clip(np.searchsorted(gt.stamps_s, stamps), 1, len(gt) - 1)
    near = np.where(np.abs(gt.stamps_s[near - 1] - stamps) < np.abs(gt.stamps_s[near] - stamps),
                    near - 1, near)
    has_gt = np.abs(gt.stamps_s[near] - stamps) < 0.02
    all_poses = gt.poses()
    frames = [f for f, ok in zip(dataset_frames(dataset), has_gt) if ok]
    poses = all_poses[near[has_gt]]
    n = len(frames)
    kf_idx = set(np.linspace(0, n - 1, min(keyframes, n)).round().astype(int).tolist())
    engine = MapEngine(dataset.camera, dataclasses.replace(config, worker="inline",
                                                           max_keyframes=max(keyframes, 2),
                                                           cull_redundancy=0.0))
    t0 = time.perf_counter()
    for i in sorted(kf_idx):
        f = frames[i]
        engine.add(KeyframeInput(f.index, f.timestamp_s, poses[i], f.gray,
                                 np.zeros(0, np.int64), np.zeros((0, 2)), np.zeros((0, 3)),
                                 np.zeros(0)))
    build_s = time.perf_counter() - t0
    others = [i for i in range(n) if i not in kf_idx] or list(range(n))
    picks = np.array(others)[np.linspace(0, len(others) - 1, min(queries, len(others)))
                             .round().astype(int)]
    ms, cpu_ms, errors, found = [], [], [], 0
    for i in picks:
        f = frames[int(i)]
        t, c = time.perf_counter(), time.process_time()
        result = engine.relocalise(f.gray, f.timestamp_s)
        ms.append((time.perf_counter() - t) * 1e3)
        cpu_ms.append((time.process_time() - c) * 1e3)
        if result is not None:
            found += 1
            errors.append(float(np.linalg.norm(result.T_w_c[:3, 3] - poses[int(i)][:3, 3])))
    return {
        "keyframes": len(engine.map), "points": len(engine.map.points),
        "build_s": build_s, "queries": len(picks), "relocalised": found,
        "query_ms_median": float(np.median(ms)), "query_ms_p99": float(np.percentile(ms, 99)),
        "query_cpu_ms_median": float(np.median(cpu_ms)),
        "query_cpu_ms_p99": float(np.percentile(cpu_ms, 99)),
        "position_error_m_median": float(np.median(errors)) if errors else None,
        "position_error_m_max": float(np.max(errors)) if errors else None,
        "size": f"{dataset.camera.width}x{dataset.camera.height}",
    }


def bench_live(config: Config, dataset_path: str, max_frames: int | None = None
               ) -> dict[str, Any]:
    """Front-end ms per frame with the map off, inline and in its process (one run each,
    same frames, decoded once beforehand)."""
    from monoslam.tools.io.datasets import open_dataset
    from monoslam.tools.offline import finish_keyframe_map, open_keyframe_map, run_frontend

    dataset = open_dataset(dataset_path, max_frames=max_frames)
    frames = dataset_frames(dataset)
    out: dict[str, Any] = {}
    for mode in ("off", "inline", "process", "off_again"):
        reloc = None
        if mode in ("inline", "process"):
            cfg = dataclasses.replace(config.keyframe_map, worker=mode)
            # live behaviour: a full worker queue drops a keyframe rather than waiting
            reloc = open_keyframe_map(dataset.camera, cfg, lossless=False)
        c0 = time.process_time()
        run = run_frontend(_FrameList(dataset.camera, frames), config.frontend,
                           progress=False, relocaliser=reloc)
        cpu_ms = (time.process_time() - c0) * 1e3 / max(len(frames), 1)
        entry: dict[str, Any] = {
            "cpu_ms_per_frame": cpu_ms,  # this process only: the worker's CPU is its own
            "ms_median": float(np.median(run.ms_per_frame)),
            "ms_mean": float(np.mean(run.ms_per_frame)),
            "ms_p99": float(np.percentile(run.ms_per_frame, 99)),
        }
        if reloc is not None:
            finish_keyframe_map(run, reloc)
            assert run.keyframe_map is not None
            entry.update(keyframes=run.keyframe_map["keyframes_added"],
                         dropped=run.keyframe_map["keyframes_dropped"],
                         insert_ms_median=run.keyframe_map["insert_ms_median"])
        out[mode] = entry
    base = 0.5 * (out["off"]["ms_median"] + out["off_again"]["ms_median"])
    base_mean = 0.5 * (out["off"]["ms_mean"] + out["off_again"]["ms_mean"])
    for mode in ("inline", "process"):
        out[mode]["ratio_median"] = out[mode]["ms_median"] / base
        out[mode]["ratio_mean"] = out[mode]["ms_mean"] / base_mean
    return out


def bench_saved_map(config: Config, dataset_path: str, map_path: str,
                    max_frames: int | None = None) -> dict[str, Any]:
    """Two runs of one dataset: the first saves its map to ``map_path``, the second loads
    it. The saved map's frame is fixed by aligning the map's own keyframe poses to the
    ground truth (Sim(3)); the second run's ATE is measured in that frame with that
    alignment, unchanged (a run that did not localise in the map scores badly), against
    the first run's ATE (its own alignment)."""
    from monoslam.backends.sim3 import Sim3
    from monoslam.tools.io.datasets import open_dataset
    from monoslam.tools.io.evaluation import evaluate
    from monoslam.tools.io.trajectory import Trajectory
    from monoslam.tools.offline import finish_keyframe_map, open_keyframe_map, run_frontend

    dataset = open_dataset(dataset_path, max_frames=max_frames)
    gt = dataset.groundtruth
    if gt is None:
        raise ValueError(f"{dataset_path}: the saved-map benchmark needs ground truth")
    frames = dataset_frames(dataset)
    out: dict[str, Any] = {}
    alignment = None
    for name, load in (("first", None), ("second", map_path)):
        reloc = open_keyframe_map(dataset.camera, config.keyframe_map, map_file=load)
        run = run_frontend(_FrameList(dataset.camera, frames), config.frontend,
                           progress=False, relocaliser=reloc)
        finish_keyframe_map(run, reloc, map_path if load is None else None)
        own = evaluate(gt, run.trajectory, align="sim3")
        entry: dict[str, Any] = {"ate_own_alignment_m": own.ate_rmse_m,
                                 "relocalisations": run.relocalisations,
                                 "reinitialisations": run.reinitialisations}
        if alignment is None:
            a = run.map_arrays
            assert a is not None
            order = np.argsort(a["kf_timestamp_s"])
            kf_traj = Trajectory.from_poses(
                a["kf_timestamp_s"][order],
                np.stack([Sim3.from_array(a["kf_sim3"][n]).pose() for n in order]))
            fit = evaluate(gt, kf_traj, align="sim3")
            alignment = fit.alignment
            entry["map_keyframes_ate_m"] = fit.ate_rmse_m
        entry["ate_in_map_frame_m"] = evaluate(
            gt, alignment.apply(run.trajectory), align="none").ate_rmse_m
        located = [n for n, e in enumerate(run.estimates) if e.relocalised]
        entry["first_relocalised_frame"] = located[0] if located else None
        out[name] = entry
    out["ratio"] = out["second"]["ate_in_map_frame_m"] / out["first"]["ate_own_alignment_m"]
    return out


class _FrameList:
    """Decoded frames with a camera: what ``run_frontend`` iterates."""

    def __init__(self, camera: Any, frames: list[Any]) -> None:
        self.camera = camera
        self._frames = frames

    def __iter__(self):  # type: ignore[no-untyped-def]
        return iter(self._frames)

    def __len__(self) -> int:
        return len(self._frames)


def format_bench(result: dict[str, Any]) -> str:
    lines = []
    q = result.get("query")
    if q:
        err = q["position_error_m_median"]
        lines += [
            f"relocalisation query ({q['size']}, {q['keyframes']} keyframes, "
            f"{q['points']} points, built in {q['build_s']:.1f} s)",
            f"  query ms median {q['query_ms_median']:.2f}  p99 {q['query_ms_p99']:.2f}"
            f"  (CPU ms median {q['query_cpu_ms_median']:.2f}  p99 "
            f"{q['query_cpu_ms_p99']:.2f})",
            f"  relocalised {q['relocalised']} of {q['queries']}; position error median "
            + ("n/a" if err is None else f"{err * 1e3:.1f} mm, max "
               f"{q['position_error_m_max'] * 1e3:.1f} mm"),
        ]
    live = result.get("live")
    if live:
        lines.append("front end with the keyframe map | median ms | mean ms | p99 ms | ratio "
                     "median | ratio mean | CPU ms per frame (this process) | keyframes | "
                     "dropped")
        for mode in ("off", "inline", "process", "off_again"):
            e = live[mode]
            lines.append(f"  {mode:9s} | {e['ms_median']:.2f} | {e['ms_mean']:.2f} | "
                         f"{e['ms_p99']:.2f} | {e.get('ratio_median', 1.0):.3f} | "
                         f"{e.get('ratio_mean', 1.0):.3f} | {e['cpu_ms_per_frame']:.2f} | "
                         f"{e.get('keyframes', '-')} | {e.get('dropped', '-')}")
    saved = result.get("saved_map")
    if saved:
        first = saved["first"]
        lines.append(f"saved map: first run ATE {first['ate_own_alignment_m']:.4f} m (its "
                     f"keyframes in the map {first['map_keyframes_ate_m']:.4f} m)")
        for name in ("first", "second"):
            e = saved[name]
            lines.append(f"  {name} run: ATE in the map's frame {e['ate_in_map_frame_m']:.4f} "
                         f"m (own alignment {e['ate_own_alignment_m']:.4f} m), relocalised "
                         f"first at frame {e['first_relocalised_frame']}, re-initialisations "
                         f"{e['reinitialisations']}")
        lines.append(f"  ratio second (map frame) / first {saved['ratio']:.2f}")
    return "\n".join(lines)
