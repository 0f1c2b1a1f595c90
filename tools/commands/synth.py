"""``monoslam synth OUT``: render a synthetic sequence with exact ground truth (TUM folder)."""

from __future__ import annotations

import argparse
import time

from monoslam.tools.io.synth import SynthOptions, generate, write_sequence
from monoslam.tools.io.synth_motion import MOTIONS

NAME = "synth"
HELP = "render a synthetic room sequence with exact ground truth into a TUM-format folder"



def parse_size(text: str) -> tuple[int, int]:
    """``WxH`` -> (width, height)."""
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError as exc:
        raise argparse.ArgumentTypeError(f"size {text!r}: expected WxH, e.g. 640x480") from exc
    return w, h


def parse_distortion(text: str) -> tuple[str, tuple[float, ...]]:
    """``MODEL[:c1,c2,...]`` -> (model, coefficients), e.g. ``radtan:-0.28,0.07,0,0``."""
    model, _, coeffs = text.partition(":")
    try:
        values = tuple(float(c) for c in coeffs.split(",")) if coeffs else ()
    except ValueError as exc:
        raise argparse.ArgumentTypeError(
            f"distortion {text!r}: expected MODEL:c1,c2,... e.g. radtan:-0.28,0.07,0,0"
        ) from exc
    return model.lower(), values


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("out", metavar="OUT", help="output folder (created)")
    parser.add_argument("--motion", choices=MOTIONS, default="smooth", help="camera motion")
    parser.add_argument("--frames", type=int, default=300, help="number of frames (300)")
    parser.add_argument("--seed", type=int, default=0, help="seed of scene and motion (0)")
    parser.add_argument("--size", type=parse_size, default=(640, 480), metavar="WxH",
                        help="image size (640x480)")
    parser.add_argument("--fps", type=float, default=30.0, help="frame rate (30)")
    parser.add_argument("--target", action="store_true",
                        help="hang a chessboard in the first view and write target.yaml")
    parser.add_argument("--noise", type=float, default=0.0, metavar="SIGMA",
                        help="Gaussian pixel noise, grey levels (0)")
    parser.add_argument("--blur", action="store_true",
                        help="motion blur over half the frame interval (slower)")
    parser.add_argument("--exposure-drift", action="store_true",
                        help="slow gain and offset drift")
    parser.add_argument("--no-objects", action="store_true", help="an empty room, no boxes")
    parser.add_argument("--supersample", type=int, default=2,
                        help="render at this multiple of the size, then reduce (2)")
    parser.add_argument("--distortion", type=parse_distortion, default=("none", ()),
                        metavar="MODEL:C1,C2,...",
                        help="render through a lens model of CameraModel (radtan, "
                             "equidistant, davison, civera), e.g. radtan:-0.28,0.07,0,0")
    parser.add_argument("--force", action="store_true",
                        help="replace a previous synthetic sequence in OUT")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")


def options_from_args(args: argparse.Namespace) -> SynthOptions:
    width, height = args.size
    return SynthOptions(
        width=width, height=height, frames=args.frames, fps=args.fps, motion=args.motion,
        seed=args.seed, noise_sigma=args.noise, blur=args.blur,
        exposure_drift=args.exposure_drift, target=args.target,
        objects=not args.no_objects, supersample=args.supersample,
        distortion_model=args.distortion[0], distortion=args.distortion[1],
    )


def run(args: argparse.Namespace) -> int:
    options = options_from_args(args)
    t0 = time.perf_counter()
    seq = generate(options)
    out = write_sequence(seq, args.out, progress=not args.quiet, overwrite=args.force)
    elapsed = time.perf_counter() - t0
    print(f"wrote {len(seq)} frames ({options.width}x{options.height}, {options.motion}, "
          f"seed {options.seed}, path {seq.groundtruth.path_length():.2f} m) to {out} "
          f"in {elapsed:.1f} s")
    return 0
