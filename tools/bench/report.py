"""``monoslam bench report``: the results document, generated from the benchmarks' JSON.

Every figure in ``tools/docs/RESULTS.md`` (and in the README's headline block between
``<!-- results:begin -->`` and ``<!-- results:end -->``) comes from a saved JSON file under
``tools/docs/results/``, one per entry below, holding the command that produced it, the
commit, the date, the load average and the command's own ``--json`` output. ``--run``
re-measures (all entries, or those named with ``--only``) and saves the JSON; without it the
documents are rendered from the saved JSON alone, so regenerating changes no figure that was
not re-measured.
"""

from __future__ import annotations

import argparse
import json
import os
import shlex
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

NAME = "report"  # a subcommand of ``monoslam bench``
HELP = ("generate tools/docs/RESULTS.md (and the README's results block) from saved JSON; "
        "--run re-measures")

BEGIN, END = "<!-- results:begin -->", "<!-- results:end -->"
DATA_PLACEHOLDER, JSON_PLACEHOLDER, PLOT_PLACEHOLDER = "{data}", "{json_file}", "{plot_file}"

Renderer = Callable[[Any], str]


@dataclass(frozen=True)
class Entry:
    """One measured section of the results document.

    ``commands`` are ``monoslam`` argument lists; ``{data}`` stands for a data folder and
    ``{json_file}`` for a file the command writes its JSON into (otherwise its stdout is the
    JSON); ``{plot_file}`` for a PNG kept beside the saved JSON (``NAME.png``, or
    ``NAME_DATASET.png`` per dataset) and linked from the document. ``per_dataset``
    repeats the command for every dataset with ground truth found under ``--data``
    (``{data}`` is then that dataset's folder). ``render`` turns the saved result (one
    JSON value, or a list of them for ``per_dataset``) into markdown.
    """

    name: str
    title: str
    commands: tuple[tuple[str, ...], ...]
    render: Renderer
    per_dataset: bool = False
    needs_data: bool = False
    about: str = ""
    headline: bool = field(default=False)
    headline_render: Renderer | None = None
    """The README's shorter form of ``render`` (None: the same as in RESULTS.md)."""


# ---------------------------------------------------------------- renderers
def _render_frontend(result: dict[str, Any]) -> str:
    from monoslam.tools.bench.frontend import format_bench

    return format_bench(result)


def _render_frontend_headline(result: dict[str, Any]) -> str:
    from monoslam.tools.bench.frontend import format_bench

    return format_bench(result, detail=False)


def _render_consistency(result: dict[str, Any]) -> str:
    from monoslam.tools.bench.consistency import format_nees

    return format_nees(result)


def _render_robustness(rows: list[dict[str, Any]]) -> str:
    from monoslam.tools.bench.robustness import format_robustness

    return format_robustness(rows)


def _render_backend(result: dict[str, Any]) -> str:
    from monoslam.tools.bench.backend import format_bench

    return format_bench(result)


def _render_keyframe_map(result: dict[str, Any]) -> str:
    from monoslam.tools.bench.keyframe_map import format_bench

    return format_bench(result)


def _render_compare(result: dict[str, Any]) -> str:
    from monoslam.tools.compare import format_table

    return format_table(result)


def _per_dataset(render: Renderer) -> Renderer:
    """The renderer of a ``per_dataset`` entry: ``render`` of each dataset's summary under
    the dataset's name."""
    def render_runs(runs: list[dict[str, Any]]) -> str:
        return "\n\n".join(f"**{run['dataset']}**\n\n{render(run['summary'])}"
                           for run in runs)
    return render_runs


def _render_accuracy(result: dict[str, Any]) -> str:
    from monoslam.tools.bench.accuracy import format_table

    return format_table(result)


def _num(value: Any, spec: str) -> str:
    return "n/a" if value is None else format(value, spec)


def _render_sequences(runs: list[dict[str, Any]]) -> str:
    """One row per real sequence from ``monoslam run DATA --json`` summaries."""
    lines = ["| sequence | frames | ATE [% of path] | ATE [m] | tracked | re-inits "
             "| features in state | ms/frame median | p99 |",
             "|---|---|---|---|---|---|---|---|---|"]
    for run in runs:
        s = run["summary"]
        lines.append(
            f"| {run['dataset']} | {s.get('frames')} | {_num(s.get('ate_percent_of_path'), '.2f')} "
            f"| {_num(s.get('ate_rmse_m'), '.4f')} | {_num(s.get('tracked_fraction'), '.3f')} "
            f"| {s.get('reinitialisations')} | {_num(s.get('features_in_state_mean'), '.1f')} "
            f"| {_num(s.get('ms_per_frame_median'), '.1f')} "
            f"| {_num(s.get('ms_per_frame_p99'), '.1f')} |")
    return "\n".join(lines)


def _render_unscored(run: dict[str, Any]) -> str:
    """One row for a real sequence without ground truth: tracking and cost only."""
    return "\n".join([
        "| sequence | frames | tracked | re-inits | relocalisations | loops closed "
        "| features in state | measured | ms/frame median | p99 |",
        "|---|---|---|---|---|---|---|---|---|---|",
        f"| {Path(str(run.get('dataset'))).name} | {run.get('frames')} "
        f"| {_num(run.get('tracked_fraction'), '.3f')} | {run.get('reinitialisations')} "
        f"| {run.get('relocalisations')} | {run.get('loops_closed')} "
        f"| {_num(run.get('features_in_state_mean'), '.1f')} "
        f"| {_num(run.get('features_measured_mean'), '.1f')} "
        f"| {_num(run.get('ms_per_frame_median'), '.1f')} "
        f"| {_num(run.get('ms_per_frame_p99'), '.1f')} |"])


ENTRIES: tuple[Entry, ...] = (
    Entry("sequences", "Real sequences, defaults, front-end seed 0",
          (("run", DATA_PLACEHOLDER, "--seed", "0", "--json"),), _render_sequences,
          per_dataset=True, needs_data=True, headline=True,
          about="ATE after a Sim(3) alignment to the ground truth (scale is unobservable "
                "monocularly); tracked is the fraction of frames with a pose."),
    Entry("desk", "A real hand-held sequence without ground truth (handheld_desk)",
          (("run", DATA_PLACEHOLDER + "/handheld_desk", "--fps", "30", "--seed", "0",
            "--json"),), _render_unscored, needs_data=True,
          about="A phone camera (Civera radial distortion) over a cluttered desk, 359 "
                "frames: whether the defaults keep tracking on a camera they were not chosen "
                "on, and what a frame costs as the state fills."),
    Entry("accuracy_data", "Accuracy over the real sequences and front-end seeds 0-9",
          (("bench", "accuracy", "--data", DATA_PLACEHOLDER, "--motions", "", "--seeds", "0-9",
            "--jobs", "2", "--json", JSON_PLACEHOLDER),), _render_accuracy,
          needs_data=True, headline=True,
          about="The judge of estimator changes: per sequence the median and the worst ATE "
                "(% of the ground-truth path, Sim(3)-aligned) over ten front-end seeds."),
    Entry("accuracy_rendered", "Accuracy over the rendered suite (clean and realistic camera)",
          (("bench", "accuracy", "--seeds", "0-2", "--render-seeds", "1", "--frames", "150",
            "--jobs", "2", "--json", JSON_PLACEHOLDER),), _render_accuracy,
          about="Every motion of `monoslam synth`, rendered at 640x480 with the clean camera "
                "and with `--sensor realistic` (blur, rolling shutter, exposure, noise, JPEG, "
                "distortion, calibration error)."),
    Entry("accuracy_single_frame",
          "Accuracy over the real sequences with the single-frame start",
          (("bench", "accuracy", "--config", "tools/configs/single_frame_start.yaml",
            "--data", DATA_PLACEHOLDER, "--motions", "", "--seeds", "0-9", "--jobs", "2",
            "--json", JSON_PLACEHOLDER),), _render_accuracy, needs_data=True,
          about="The same sequences and seeds as above with `frontend.multiview_start` off: "
                "the EKF starts on the first frame with features of unknown depth."),
    Entry("accuracy_single_frame_rendered",
          "Accuracy over the rendered suite with the single-frame start",
          (("bench", "accuracy", "--config", "tools/configs/single_frame_start.yaml",
            "--seeds", "0-2", "--render-seeds", "1", "--frames", "150", "--jobs", "2",
            "--json", JSON_PLACEHOLDER),), _render_accuracy),
    Entry("frontend", "Front-end cost per frame (rendered 640x480)",
          (("bench", "frontend", "--json"),), _render_frontend, headline=True,
          headline_render=_render_frontend_headline,
          about="Frontend.process only, rendering excluded; one BLAS thread."),
    Entry("consistency", "Filter consistency (NEES, rendered, known target)",
          (("bench", "consistency", "--json"),), _render_consistency,
          about="Normalised estimation error squared of the camera pose; a consistent "
                "filter's mean NEES equals the pose's degrees of freedom."),
    Entry("robustness", "Robustness: frame rates, jolts, dropped frames",
          (("bench", "robustness", "--json"),), _render_robustness),
    Entry("compare_teddy", "Filter vs smoother on TUM fr3/teddy",
          (("compare", DATA_PLACEHOLDER + "/tum_fr3_teddy", "--methods",
            "ekf,isam2,batch,loop,map_ba,live_isam2,live_optimised", "--json"),),
          _render_compare, needs_data=True,
          about="After the run (isam2, batch, the keyframe map's loop-corrected keyframes, "
                "map_ba: BA over the whole map) and as a live user gets it (live_isam2, "
                "live_optimised: each frame's pose as published at that frame)."),
    Entry("sweep_data", "Filter vs smoother per unit of computation on the real sequences",
          (("compare", DATA_PLACEHOLDER, "--sweep", "--json", "--plot", PLOT_PLACEHOLDER),),
          _per_dataset(_render_compare), per_dataset=True, needs_data=True,
          about="Strasdat et al. 2010's question on real data: feature budgets 15 / 25 / 40 "
                "x keyframe every 5 / 10 / 20 frames, ATE against the cost per frame of the "
                "EKF alone and with iSAM2 or batch BA on its keyframes (front-end seed 0)."),
    Entry("backend", "GTSAM backend cost per keyframe",
          (("bench", "backend", "--json"),), _render_backend),
    Entry("keyframe_map", "Keyframe map: relocalisation query and a dark gap",
          (("bench", "keyframe-map", "--query", DATA_PLACEHOLDER + "/tum_fr3_teddy", "--dark",
            DATA_PLACEHOLDER + "/tum_fr3_teddy", "--blackout", "100:15", "--clean", "--json"),),
          _render_keyframe_map, needs_data=True,
          about="Relocalisation queries against a map built from the ground-truth poses, "
                "and TUM teddy with frames 100-114 black: map off, on, and on without the "
                "blackout."),
    Entry("keyframe_map_dark_data", "Keyframe map: five black frames on every real sequence",
          (("bench", "keyframe-map", "--dark", DATA_PLACEHOLDER, "--blackout", "20:5",
            "--clean", "--json"),),
          _per_dataset(_render_keyframe_map), per_dataset=True, needs_data=True,
          about="Frames 20-24 of each real sequence black (the KITTI clips have 51 frames): "
                "map off, on, and on without the blackout (front-end seed 0)."),
)


# ---------------------------------------------------------------- measuring
def datasets_with_groundtruth(data: Path) -> list[Path]:
    """The dataset folders under ``data`` that ``monoslam run`` evaluates against ground
    truth (those whose summary carries an ATE), sorted by name."""
    from monoslam.tools.io.datasets import open_dataset

    found = []
    for folder in sorted(p for p in data.iterdir() if p.is_dir()):
        try:
            dataset = open_dataset(str(folder))
        except (ValueError, OSError):
            continue
        if getattr(dataset, "groundtruth", None) is not None:
            found.append(folder)
    return found


def _git(*args: str) -> str:
    try:
        out = subprocess.run(["git", *args], capture_output=True, text=True, check=True,
                             cwd=Path(__file__).resolve().parent)
        return out.stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def run_command(argv: Sequence[str]) -> Any:
    """Run ``monoslam ARGV`` in a fresh interpreter and return its JSON result."""
    with tempfile.TemporaryDirectory() as tmp:
        json_file = str(Path(tmp) / "result.json")
        full = [a.replace(JSON_PLACEHOLDER, json_file) for a in argv]
        cmd = [sys.executable, "-c",
               "from monoslam.tools.cli import main; raise SystemExit(main())", *full]
        proc = subprocess.run(cmd, capture_output=True, text=True,
                              env={**os.environ, "OMP_NUM_THREADS": "1",
                                   "OPENBLAS_NUM_THREADS": "1"})
        if proc.returncode != 0:
            tail = (proc.stderr.strip().splitlines() or ["(no output)"])[-1]
            raise RuntimeError(f"monoslam {' '.join(full)} failed: {tail}")
        if JSON_PLACEHOLDER in " ".join(argv):
            return json.loads(Path(json_file).read_text())
        return json.loads(proc.stdout)


def measure(entry: Entry, data: Path, results_folder: Path | None = None) -> dict[str, Any]:
    """Run an entry's commands; the record saved as ``results/NAME.json``. Plots
    (``{plot_file}``) are written into ``results_folder`` and listed under ``plots``."""
    commands: list[list[str]] = []
    results: list[Any] = []
    plots: list[str] = []
    folders = datasets_with_groundtruth(data) if entry.per_dataset else [data]
    for folder in folders:
        plot_name = (f"{entry.name}_{folder.name}.png" if entry.per_dataset
                     else f"{entry.name}.png")
        plot_path = (results_folder or Path(tempfile.gettempdir())) / plot_name
        for argv in entry.commands:
            concrete = [a.replace(DATA_PLACEHOLDER, str(folder))
                        .replace(PLOT_PLACEHOLDER, str(plot_path)) for a in argv]
            if PLOT_PLACEHOLDER in " ".join(argv):
                plots.append(plot_name)
            result = _scrubbed(run_command(concrete), data)
            if entry.per_dataset:
                result = {"dataset": folder.name, "summary": result}
            commands.append(concrete)
            results.append(result)
    shown = [["monoslam", *(_shown_argument(a, data) for a in c)] for c in commands]
    return {
        "commands": [" ".join(c) for c in shown],
        "commit": _git("rev-parse", "--short", "HEAD"),
        "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
        "load_average": [round(v, 2) for v in os.getloadavg()],
        "cores": os.cpu_count(),
        "result": results if entry.per_dataset else results[0],
        "plots": plots,
    }


def _shown_argument(arg: str, data: Path) -> str:
    """An argument as a user would type it: the data folder as ``DATA``, the JSON file the
    report reads as ``RESULT.json``, a plot as its file name, shell quoting where needed
    (an empty value)."""
    if arg.endswith(".png"):
        arg = Path(arg).name
    return shlex.quote(_relative(arg, data).replace(JSON_PLACEHOLDER, "RESULT.json"))


def _relative(arg: str, data: Path) -> str:
    """A data path written with ``DATA`` for the data folder (no machine paths)."""
    return arg.replace(str(data), "DATA")


def _scrubbed(value: Any, data: Path) -> Any:
    """``value`` (parsed JSON) with the data folder's path written as ``DATA``."""
    if isinstance(value, str):
        return _relative(value, data)
    if isinstance(value, list):
        return [_scrubbed(v, data) for v in value]
    if isinstance(value, dict):
        return {k: _scrubbed(v, data) for k, v in value.items()}
    return value


# ---------------------------------------------------------------- rendering
def render_entry(entry: Entry, record: dict[str, Any]) -> str:
    lines = [f"## {entry.title}", ""]
    if entry.about:
        lines += [entry.about, ""]
    lines += ["```sh", *record["commands"], "```", "",
              f"Measured at commit `{record['commit']}` on {record['date']}, "
              f"{record['cores']} cores, load average {record['load_average'][0]:.2f}.", "",
              entry.render(record["result"]), ""]
    lines += [f"![{name}](results/{name})\n" for name in record.get("plots", [])]
    return "\n".join(lines)


def render_document(records: dict[str, dict[str, Any]]) -> str:
    """The whole RESULTS.md from the saved records (entries without a record are listed
    as not measured)."""
    lines = ["# Results", "",
             "Generated by `monoslam bench report` from the JSON in `tools/docs/results/`; "
             "do not edit by hand. `DATA` is the folder of real sequences "
             "(`--data`, default `../shared/data`). Re-measure with "
             "`monoslam bench report --run [--only NAME]`.", ""]
    missing = []
    for entry in ENTRIES:
        if entry.name in records:
            lines.append(render_entry(entry, records[entry.name]))
        else:
            missing.append(entry.name)
    if missing:
        lines += ["## Not measured yet", "", ", ".join(f"`{m}`" for m in missing), ""]
    return "\n".join(lines).rstrip() + "\n"


def render_headline(records: dict[str, dict[str, Any]]) -> str:
    """The README's results block: the headline entries, rendered as in RESULTS.md or in
    their shorter form (``Entry.headline_render``)."""
    parts = [BEGIN, ""]
    for entry in ENTRIES:
        if entry.headline and entry.name in records:
            record = records[entry.name]
            parts += [f"**{entry.title}** (`{record['commands'][0]}`"
                      + (" and the other datasets" if len(record["commands"]) > 1 else "")
                      + f"; commit `{record['commit']}`):", "",
                      (entry.headline_render or entry.render)(record["result"]), ""]
    parts += ["All results, with their commands: [tools/docs/RESULTS.md](tools/docs/RESULTS.md).",
              "", END]
    return "\n".join(parts)


def replace_block(text: str, block: str) -> str:
    """``text`` with the part between the results markers replaced by ``block``."""
    start, stop = text.find(BEGIN), text.find(END)
    if start < 0 or stop < start:
        raise ValueError(f"the README has no {BEGIN} ... {END} block")
    return text[:start] + block + text[stop + len(END):]


def load_records(folder: Path) -> dict[str, dict[str, Any]]:
    names = {e.name for e in ENTRIES}
    return {p.stem: json.loads(p.read_text()) for p in sorted(folder.glob("*.json"))
            if p.stem in names}


# ---------------------------------------------------------------- command line
def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--run", action="store_true",
                        help="re-measure (all entries, or --only) and save their JSON")
    parser.add_argument("--only", metavar="NAMES",
                        help="comma-separated entries to re-measure: "
                             + ",".join(e.name for e in ENTRIES))
    parser.add_argument("--data", default="../shared/data",
                        help="folder of real sequences (default ../shared/data)")
    parser.add_argument("--results", default="tools/docs/results",
                        help="folder of the saved JSON (default tools/docs/results)")
    parser.add_argument("--out", default="tools/docs/RESULTS.md",
                        help="the results document to write (default tools/docs/RESULTS.md)")
    parser.add_argument("--readme", default="README.md",
                        help="README whose results block is rewritten ('' to leave it)")


def run(args: argparse.Namespace) -> int:
    results = Path(args.results)
    data = Path(args.data).resolve()
    known = {e.name: e for e in ENTRIES}
    only = [n.strip() for n in (args.only or "").split(",") if n.strip()]
    unknown = sorted(set(only) - set(known))
    if unknown:
        raise ValueError(f"--only: {unknown} not among {sorted(known)}")
    if args.run:
        results.mkdir(parents=True, exist_ok=True)
        for entry in (known[n] for n in only) if only else ENTRIES:
            if entry.needs_data and not data.is_dir():
                print(f"report: {entry.name} skipped: no data folder {args.data}",
                      file=sys.stderr)
                continue
            print(f"report: measuring {entry.name} ...", file=sys.stderr, flush=True)
            record = measure(entry, data, results)
            path = results / f"{entry.name}.json"
            path.write_text(json.dumps(record, indent=1) + "\n")
            print(f"report: wrote {path}", file=sys.stderr)
    records = load_records(results)
    Path(args.out).write_text(render_document(records))
    print(f"report: wrote {args.out} ({len(records)} of {len(ENTRIES)} entries measured)",
          file=sys.stderr)
    if args.readme:
        readme = Path(args.readme)
        readme.write_text(replace_block(readme.read_text(), render_headline(records)))
        print(f"report: rewrote the results block of {readme}", file=sys.stderr)
    return 0
