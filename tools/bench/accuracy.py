"""The accuracy judge (issue 25): the defaults over every dataset with ground truth and a
rendered suite, with several front-end seeds per sequence.

A *sequence* is a dataset folder found under ``--data`` (TUM, EuRoC, KITTI, anything
:func:`~monoslam.tools.io.datasets.detect_format` recognises; folders without ground
truth are skipped with a note) or one rendered ``monoslam synth`` sequence (a motion, a
camera -- ``clean`` or ``realistic`` -- and a render seed). Rendered sequences are written
once to a cache folder (``--cache``, keyed by their :class:`SynthOptions`) and read back
like any dataset, so a cached sequence gives exactly the figures of
``monoslam run FOLDER --seed K --json``. A *run* is one sequence with one front-end seed;
each run is :func:`run_summary` -- the computation of ``monoslam run``: the offline front
end (:func:`~monoslam.tools.offline.run_frontend`), the keyframe map when the
configuration enables it, and :func:`~monoslam.tools.offline.summarise` (Sim(3) ATE).

Per sequence the table gives the median and worst ATE (% of the ground-truth path) over
the seeds, the median and lowest tracked fraction, the re-initialisations (summed over the
seeds) and the median of the runs' median ms per frame. A run that yields no ATE (too few
tracked poses) is a *failure*: it counts as infinitely bad for median and worst.

The overall line takes the median over sequences of each sequence's median (every
sequence counts once, whatever its number of seeds) and the worst over all runs.

The verdict (``--compare OLD.json``, :func:`verdict`): keep a change only if the overall
median falls and no sequence's worst rises (sequences in only one of the two files are
listed and not judged).
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import logging
import math
import os
import shutil
import sys
import tempfile
import time
from collections.abc import Callable, Iterable, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from multiprocessing import get_context
from pathlib import Path
from typing import Any

import numpy as np
from monoslam.tools.config import Config, add_config_arguments, config_from_args

log = logging.getLogger(__name__)

CAMERAS = ("clean", "realistic")
# the figures of a run kept in the results (the rest of the summary is left out to keep
# the file small; every key here is one of ``summarise``'s)
RUN_KEYS = ("ate_percent_of_path", "ate_rmse_m", "scale", "path_length_m",
            "associated_poses", "tracked_fraction", "lost_frames", "reinitialisations",
            "relocalisations", "frames", "frames_skipped", "ms_per_frame_median",
            "ms_per_frame_p99", "features_in_state_mean", "features_measured_mean",
            "started_from_target")


@dataclass(frozen=True)
class BenchSequence:
    """One sequence of the bench: its name in the table, its folder, and for a rendered one
    the options to render it with (``synth``; None for a dataset)."""

    name: str
    path: Path
    group: str  # "data" or "rendered"
    synth: Any = None  # SynthOptions


# ---------------------------------------------------------------- the sequences
def find_datasets(folders: Iterable[str | Path]) -> tuple[list[BenchSequence], list[str]]:
    """The datasets with ground truth in ``folders`` (a folder that is a dataset itself, or
    whose sub-folders are), sorted by name; and one note per folder skipped (no ground
    truth, unreadable)."""
    from monoslam.tools.io.datasets import DatasetError, detect_format, open_dataset

    found: list[BenchSequence] = []
    notes: list[str] = []
    for folder in folders:
        folder = Path(folder)
        if not folder.is_dir():
            raise ValueError(f"--data {folder}: no such folder")
        try:
            detect_format(folder)
            candidates = [folder]
        except DatasetError:
            candidates = sorted(p for p in folder.iterdir() if p.is_dir())
        for path in candidates:
            try:
                detect_format(path)
                dataset = open_dataset(path)
            except (DatasetError, ValueError) as exc:
                notes.append(f"{path.name}: skipped, not a dataset ({exc})")
                continue
            if dataset.groundtruth is None:
                notes.append(f"{path.name}: skipped, no ground truth")
                continue
            found.append(BenchSequence(path.name, path, "data"))
    return found, notes


def synth_options(motion: str, camera: str, seed: int, frames: int | None,
                  size: tuple[int, int]) -> Any:
    """The :class:`SynthOptions` of ``monoslam synth --motion MOTION --camera CAMERA --seed
    SEED [--frames FRAMES] --size WxH``."""
    from monoslam.tools.io.synth import SynthOptions
    from monoslam.tools.io.synth_motion import motion_defaults

    if camera not in CAMERAS:
        raise ValueError(f"camera {camera!r}: one of {list(CAMERAS)}")
    default_frames, fps = motion_defaults(motion)
    options = SynthOptions(width=size[0], height=size[1], motion=motion, seed=seed, fps=fps,
                           frames=frames if frames is not None else default_frames)
    return options.with_realistic_camera() if camera == "realistic" else options


def rendered_suite(motions: Sequence[str], cameras: Sequence[str], seeds: Sequence[int],
                   frames: int | None, size: tuple[int, int], cache: Path
                   ) -> list[BenchSequence]:
    """Every (motion, camera, render seed) as a sequence in ``cache`` (not rendered yet:
    :func:`render`)."""
    out = []
    for motion in motions:
        for camera in cameras:
            for seed in seeds:
                options = synth_options(motion, camera, seed, frames, size)
                out.append(BenchSequence(f"synth {motion} {camera} s{seed}",
                                         cache / cache_key(options), "rendered", options))
    return out


def cache_key(options: Any) -> str:
    """A folder name that changes with any option (a hash of all of them) and with what
    the writer writes beside the images (``synth.WRITTEN_FORMAT``)."""
    from monoslam.tools.io.synth import WRITTEN_FORMAT

    text = json.dumps({"options": dataclasses.asdict(options), "format": WRITTEN_FORMAT},
                      sort_keys=True, default=str)
    digest = hashlib.sha256(text.encode()).hexdigest()[:12]
    return f"{options.motion}-{options.seed}-{digest}"


def render(sequence: BenchSequence) -> str:
    """Write ``sequence`` into its cache folder unless it is there already (written to a
    temporary sibling and renamed, so a folder present is complete). Returns its name."""
    from monoslam.tools.io.synth import generate, write_sequence

    if sequence.synth is None or (sequence.path / "rgb.txt").is_file():
        return sequence.name
    sequence.path.parent.mkdir(parents=True, exist_ok=True)
    partial = Path(tempfile.mkdtemp(prefix=sequence.path.name + ".", dir=sequence.path.parent))
    try:
        write_sequence(generate(sequence.synth), partial, progress=False, overwrite=True)
        try:
            partial.rename(sequence.path)
        except OSError:  # another process finished it first
            if not (sequence.path / "rgb.txt").is_file():
                raise
    finally:
        shutil.rmtree(partial, ignore_errors=True)
    return sequence.name


# ---------------------------------------------------------------- one run
def run_summary(path: str | Path, config: Config, seed: int,
                keyframe_map: bool | None = None) -> dict[str, Any]:
    """The summary ``monoslam run PATH --seed SEED --json`` prints (the same calls in the
    same order): the target.yaml beside the data if there is one, the keyframe map when
    ``keyframe_map`` (None: ``config.keyframe_map.enabled``)."""
    from monoslam.tools.io.datasets import open_dataset
    from monoslam.tools.offline import (
        finish_keyframe_map,
        load_target,
        open_keyframe_map,
        run_frontend,
        summarise,
    )

    dataset = open_dataset(path)
    target_file = Path(path) / "target.yaml"
    target = load_target(target_file) if target_file.is_file() else None
    use_map = config.keyframe_map.enabled if keyframe_map is None else keyframe_map
    relocaliser = open_keyframe_map(dataset.camera, config.keyframe_map) if use_map else None
    try:
        result = run_frontend(dataset, config.frontend, target=target, seed=seed,
                              progress=False, relocaliser=relocaliser)
        if relocaliser is not None:
            finish_keyframe_map(result, relocaliser)
            relocaliser = None
    finally:
        if relocaliser is not None:
            relocaliser.close()
    if not result.estimates:
        raise ValueError(f"{path}: no frame was processed")
    summary = summarise(result, dataset.groundtruth)
    summary["dataset"] = str(path)
    return summary


def _run_job(path: str, config: Config, seed: int, keyframe_map: bool | None
             ) -> dict[str, Any]:
    """A worker's job: one run, reduced to :data:`RUN_KEYS` (an error becomes a failed
    run with its message)."""
    try:
        summary = run_summary(path, config, seed, keyframe_map)
    except Exception as exc:  # one broken run must not end the bench
        log.warning("%s seed %d failed: %s", path, seed, exc)
        return {"error": f"{type(exc).__name__}: {exc}"}
    return {k: summary.get(k) for k in RUN_KEYS}


# ---------------------------------------------------------------- the bench
def parallel_map(jobs: int, calls: Sequence[tuple[Callable[..., Any], tuple[Any, ...]]],
                 progress: Callable[[int, int], None] | None = None) -> list[Any]:
    """``fn(*args)`` of every call, in order, over ``jobs`` worker processes (1: here).
    Workers are spawned (not forked: the keyframe map runs threads)."""
    if jobs <= 1 or len(calls) <= 1:
        out = []
        for i, (fn, args) in enumerate(calls):
            out.append(fn(*args))
            if progress:
                progress(i + 1, len(calls))
        return out
    results: list[Any] = [None] * len(calls)
    with ProcessPoolExecutor(max_workers=jobs, mp_context=get_context("spawn"),
                             initializer=_worker_init) as pool:
        futures = {pool.submit(fn, *args): i for i, (fn, args) in enumerate(calls)}
        for done, future in enumerate(as_completed(futures), 1):
            results[futures[future]] = future.result()
            if progress:
                progress(done, len(calls))
    return results


def _worker_init() -> None:
    """One BLAS thread per worker (the jobs are the parallelism)."""
    for name in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ[name] = "1"


def bench_accuracy(config: Config, sequences: Sequence[BenchSequence], seeds: Sequence[int],
                   *, jobs: int = 1, keyframe_map: bool | None = None,
                   notes: Sequence[str] = (), progress: bool = False) -> dict[str, Any]:
    """Render what is missing, run every (sequence, seed), and aggregate.

    Returns a JSON-ready mapping: ``seeds``, ``notes``, ``runs`` (one per sequence and
    seed: ``sequence``, ``group``, ``seed``, the keys of :data:`RUN_KEYS` or ``error``),
    ``sequences`` (:func:`aggregate` per sequence, in order), ``overall`` and one overall
    line per group (``groups``), ``wall_s``."""
    t0 = time.perf_counter()

    def report(stage: str) -> Callable[[int, int], None] | None:
        if not progress:
            return None
        return lambda done, total: print(f"\r{stage} {done}/{total}", end="" if done < total
                                         else "\n", file=sys.stderr, flush=True)

    to_render = [s for s in sequences if s.synth is not None]
    parallel_map(jobs, [(render, (s,)) for s in to_render], report("render"))
    cells = [(s, seed) for s in sequences for seed in seeds]
    results = parallel_map(jobs, [(_run_job, (str(s.path), config, seed, keyframe_map))
                                  for s, seed in cells], report("runs"))
    runs = [{"sequence": s.name, "group": s.group, "seed": seed, **r}
            for (s, seed), r in zip(cells, results, strict=True)]
    per_sequence = [aggregate(s.name, s.group, [r for r in runs if r["sequence"] == s.name])
                    for s in sequences]
    groups = sorted({s.group for s in sequences})
    return {
        "seeds": list(seeds),
        "keyframe_map": config.keyframe_map.enabled if keyframe_map is None else keyframe_map,
        "notes": list(notes),
        "sequences": per_sequence,
        "overall": overall(per_sequence, runs),
        "groups": {g: overall([p for p in per_sequence if p["group"] == g],
                              [r for r in runs if r["group"] == g]) for g in groups},
        "runs": runs,
        "wall_s": time.perf_counter() - t0,
    }


def _ate(run: dict[str, Any]) -> float:
    """A run's ATE % of path; inf for a failed run."""
    value = run.get("ate_percent_of_path")
    return math.inf if value is None else float(value)


def _finite(value: float) -> float | None:
    return value if math.isfinite(value) else None


def aggregate(name: str, group: str, runs: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """One sequence over its seeds: ``median_ate`` and ``worst_ate`` (% of path; None when
    infinite: failures), ``failures``, ``median_tracked`` and ``min_tracked``,
    ``reinitialisations`` (sum), ``ms_per_frame_median`` (median of the runs')."""
    ate = np.array([_ate(r) for r in runs], dtype=float)
    ok = [r for r in runs if "error" not in r]
    tracked = [float(r["tracked_fraction"]) for r in ok]
    ms = [float(r["ms_per_frame_median"]) for r in ok if r["ms_per_frame_median"] is not None]
    return {
        "sequence": name,
        "group": group,
        "runs": len(runs),
        "median_ate": _finite(float(np.median(ate))) if len(ate) else None,
        "worst_ate": _finite(float(np.max(ate))) if len(ate) else None,
        "failures": int(np.sum(~np.isfinite(ate))),
        "median_tracked": float(np.median(tracked)) if tracked else None,
        "min_tracked": float(np.min(tracked)) if tracked else None,
        "reinitialisations": int(sum(int(r["reinitialisations"]) for r in ok)),
        "ms_per_frame_median": float(np.median(ms)) if ms else None,
    }


def overall(per_sequence: Sequence[dict[str, Any]], runs: Sequence[dict[str, Any]]
            ) -> dict[str, Any]:
    """The median over sequences of their median ATE (a failed sequence median counts as
    infinite), the worst over all runs, and the rest over all runs."""
    medians = [math.inf if p["median_ate"] is None else p["median_ate"] for p in per_sequence]
    summary = aggregate("overall", "all", runs)
    summary["median_ate"] = _finite(float(np.median(medians))) if medians else None
    summary["sequences"] = len(per_sequence)
    return summary


def format_table(result: dict[str, Any]) -> str:
    """The markdown table of a :func:`bench_accuracy` result."""

    def num(value: Any, fmt: str) -> str:
        return "fail" if value is None else format(value, fmt)

    seeds = result["seeds"]
    lines = [f"front-end seeds {seeds[0]}-{seeds[-1]} ({len(seeds)}), keyframe map "
             f"{'on' if result['keyframe_map'] else 'off'}" if seeds else "no seeds", "",
             "| sequence | runs | median ATE % | worst ATE % | failed | tracked median "
             "| tracked min | re-inits | ms/frame |",
             "|---|---|---|---|---|---|---|---|---|"]

    def row(p: dict[str, Any], name: str) -> str:
        return (f"| {name} | {p['runs']} | {num(p['median_ate'], '.2f')} | "
                f"{num(p['worst_ate'], '.2f')} | {p['failures']} | "
                f"{num(p['median_tracked'], '.3f')} | {num(p['min_tracked'], '.3f')} | "
                f"{p['reinitialisations']} | {num(p['ms_per_frame_median'], '.1f')} |")

    lines += [row(p, p["sequence"]) for p in result["sequences"]]
    lines += [row(p, f"**overall {g}**") for g, p in result["groups"].items()]
    lines.append(row(result["overall"], "**overall**"))
    lines += [f"note: {n}" for n in result["notes"]]
    lines.append(f"wall time {result['wall_s']:.0f} s")
    return "\n".join(lines)


def verdict(new: dict[str, Any], old: dict[str, Any]) -> tuple[bool, list[str]]:
    """Keep the change of ``new`` over ``old`` only if the overall median ATE falls and no
    sequence's worst ATE rises (a failure is infinitely bad). Returns (keep, lines)."""
    def value(v: Any) -> float:
        return math.inf if v is None else float(v)

    lines = []
    old_med, new_med = value(old["overall"]["median_ate"]), value(new["overall"]["median_ate"])
    median_better = new_med < old_med
    lines.append(f"overall median ATE {old_med:.3f} -> {new_med:.3f} % "
                 f"({'better' if median_better else 'not better'})")
    old_seq = {p["sequence"]: p for p in old["sequences"]}
    new_seq = {p["sequence"]: p for p in new["sequences"]}
    worse = []
    for name, p in new_seq.items():
        if name not in old_seq:
            lines.append(f"{name}: only in the new results, not judged")
            continue
        before, after = value(old_seq[name]["worst_ate"]), value(p["worst_ate"])
        mark = "WORSE" if after > before else "ok"
        if after > before:
            worse.append(name)
        lines.append(f"{name}: worst {before:.3f} -> {after:.3f} %, median "
                     f"{value(old_seq[name]['median_ate']):.3f} -> "
                     f"{value(p['median_ate']):.3f} %  {mark}")
    lines += [f"{name}: only in the old results, not judged"
              for name in old_seq if name not in new_seq]
    if old.get("seeds") != new.get("seeds"):
        lines.append(f"note: the seeds differ ({old.get('seeds')} vs {new.get('seeds')})")
    keep = median_better and not worse
    lines.append("verdict: KEEP" if keep else
                 "verdict: REJECT (" + ("; ".join(
                     ([] if median_better else ["the overall median did not improve"])
                     + ([f"worst got worse on {', '.join(worse)}"] if worse else []))) + ")")
    return keep, lines


# ---------------------------------------------------------------- command line
NAME = "accuracy"  # a subcommand of ``monoslam bench``
HELP = ("the judge: median and worst ATE, tracked fraction, re-initialisations over every "
        "dataset with ground truth and the rendered suite, front-end seeds 0-9")


def parse_int_ranges(text: str) -> tuple[int, ...]:
    """``0-9`` or ``0,2,5-7`` -> the integers, in order."""
    out: list[int] = []
    try:
        for part in (p.strip() for p in text.split(",")):
            if not part:
                continue
            first, sep, last = part.partition("-")
            out += range(int(first), int(last) + 1) if sep else [int(first)]
    except ValueError as exc:
        raise argparse.ArgumentTypeError(f"{text!r}: expected N, N-M or a comma list of "
                                         f"them, e.g. 0-9") from exc
    return tuple(out)


# the full suite and the --quick one: a flag given on the command line wins over both
FULL: dict[str, Any] = {"seeds": tuple(range(10)), "motions": None, "cameras": CAMERAS,
                        "render_seeds": tuple(range(1, 6)), "frames": 150,
                        "size": (640, 480)}
QUICK: dict[str, Any] = {"seeds": (0, 1, 2), "motions": ("smooth", "forward", "car"),
                         "cameras": CAMERAS, "render_seeds": (1,), "frames": 60,
                         "size": (320, 240)}


def resolve_suite(args: argparse.Namespace) -> argparse.Namespace:
    """``args`` with every suite flag not given set from :data:`QUICK` (``--quick``) or
    :data:`FULL` (``motions`` None there: every motion)."""
    from monoslam.tools.io.synth_motion import ALL_MOTIONS

    defaults = QUICK if args.quick else FULL
    out = argparse.Namespace(**vars(args))
    for key, value in defaults.items():
        if getattr(out, key) is None:
            setattr(out, key, ALL_MOTIONS if key == "motions" and value is None else value)
    return out


def _names(text: str) -> tuple[str, ...]:
    return tuple(v.strip() for v in text.split(",") if v.strip())


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from monoslam.tools.commands.synth import parse_size
    from monoslam.tools.io.synth_motion import ALL_MOTIONS

    add_config_arguments(parser)
    parser.add_argument("--data", action="append", default=[], metavar="FOLDER",
                        help="a dataset folder, or a folder of them (repeatable); e.g. "
                             "../shared/data")
    parser.add_argument("--seeds", type=parse_int_ranges, default=None, metavar="N-M",
                        help="front-end seeds of every sequence (0-9; --quick: 0-2)")
    parser.add_argument("--motions", type=_names, default=None, metavar="A,B,...",
                        help=f"rendered motions (all: {','.join(ALL_MOTIONS)}; --quick: "
                             f"{','.join(QUICK['motions'])}); empty: none")
    parser.add_argument("--cameras", type=_names, default=None, metavar="A,B",
                        help="rendered cameras (clean,realistic)")
    parser.add_argument("--render-seeds", type=parse_int_ranges, default=None,
                        metavar="N-M", help="render seeds of the rendered suite (1-5; "
                                            "--quick: 1)")
    parser.add_argument("--frames", type=int, default=None,
                        help="frames per rendered sequence (150; --quick: 60; 0: each "
                             "motion's default)")
    parser.add_argument("--size", type=parse_size, default=None, metavar="WxH",
                        help="rendered image size (640x480; --quick: 320x240)")
    parser.add_argument("--quick", action="store_true",
                        help="a small set: the values marked --quick above where not given")
    parser.add_argument("--cache", type=Path,
                        default=Path(tempfile.gettempdir()) / "monoslam-bench-accuracy",
                        help="folder of the rendered sequences (kept between runs)")
    parser.add_argument("--jobs", type=int, default=1,
                        help="worker processes (1; the runs are independent, one core each)")
    parser.add_argument("--keyframe-map", action=argparse.BooleanOptionalAction, default=None,
                        help="run the keyframe map (default: keyframe_map.enabled)")
    parser.add_argument("--json", metavar="FILE", help="write the results (runs too)")
    parser.add_argument("--compare", metavar="OLD.json",
                        help="judge these results against an earlier --json file")


def load_compare(path: str | Path) -> dict[str, Any]:
    """The earlier results of ``--compare``: this command's ``--json`` file, or the
    results document's record of it (``tools/docs/results/accuracy_*.json``, the same
    under ``result``). Checked before anything runs: a wrong file is a ValueError naming
    it, not a traceback after the whole judge."""
    try:
        data = json.loads(Path(path).read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ValueError(f"--compare {path}: cannot read the results: {exc}") from exc
    if isinstance(data, dict) and "overall" not in data and isinstance(data.get("result"),
                                                                         dict):
        data = data["result"]
    if not isinstance(data, dict) or "overall" not in data:
        raise ValueError(f"--compare {path}: not the JSON of monoslam bench accuracy "
                         "(--json) or of its results-document record")
    return data


def run(args: argparse.Namespace) -> int:
    from monoslam.tools.io.synth_motion import ALL_MOTIONS

    config = config_from_args(args)
    if config is None:
        return 0
    args = resolve_suite(args)
    unknown = [m for m in args.motions if m not in ALL_MOTIONS]
    bad_cameras = [c for c in args.cameras if c not in CAMERAS]
    if unknown or bad_cameras or not args.seeds or args.jobs < 1 or args.frames < 0:
        raise ValueError(f"--motions from {list(ALL_MOTIONS)} (got {unknown}), --cameras "
                         f"from {list(CAMERAS)} (got {bad_cameras}), --seeds not empty, "
                         f"--jobs >= 1, --frames >= 0")
    sequences, notes = find_datasets(args.data)
    sequences += rendered_suite(args.motions, args.cameras, args.render_seeds,
                                args.frames or None, args.size, args.cache)
    if not sequences:
        raise ValueError("nothing to run: give --data folders with ground truth or motions")
    old = load_compare(args.compare) if args.compare else None
    result = bench_accuracy(config, sequences, args.seeds, jobs=args.jobs,
                            keyframe_map=args.keyframe_map, notes=notes,
                            progress=sys.stderr.isatty())
    print(format_table(result))
    if args.json:
        Path(args.json).write_text(json.dumps(result, indent=1))
    if old is not None:
        keep, lines = verdict(result, old)
        print("\n".join(["", f"against {args.compare}:", *lines]))
        return 0 if keep else 1
    return 0
