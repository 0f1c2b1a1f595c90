"""``monoslam synth OUT``: render a synthetic sequence with exact ground truth (TUM folder)."""

from __future__ import annotations

import argparse
import time

from monoslam.tools.io.synth import KIDNAP_TO, SynthOptions, generate, write_sequence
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


def parse_span(text: str) -> tuple[int, int]:
    """``START:LEN`` -> (start frame, number of frames)."""
    try:
        start, length = (int(v) for v in text.split(":"))
    except ValueError as exc:
        raise argparse.ArgumentTypeError(
            f"{text!r}: expected START:LEN in frames, e.g. 100:30") from exc
    return start, length


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("out", metavar="OUT", help="output folder (created)")
    parser.add_argument("--motion", choices=MOTIONS, default="smooth", help="camera motion")
    parser.add_argument("--frames", type=int, default=None,
                        help="number of frames (300; with --motion loop 300 per lap)")
    parser.add_argument("--jolt-deg", type=float, default=None, metavar="DEG",
                        help="--motion disturbance: every jolt's peak angular rate, degrees "
                             "per frame (default: random jolts of 3-5 deg/frame at 30 fps)")
    parser.add_argument("--laps", type=int, default=2,
                        help="--motion loop: laps around the room, looking outward (2)")
    parser.add_argument("--blackout", type=parse_span, default=None, metavar="START:LEN",
                        help="replace frames START..START+LEN-1 by black images")
    parser.add_argument("--kidnap", type=parse_span, default=None, metavar="START:LEN",
                        help="black frames during which the camera is moved: back along its "
                             "own path to a place seen before (--kidnap-to back), or to the "
                             "other side of the room (across: half a turn about its centre)")
    parser.add_argument("--kidnap-to", choices=KIDNAP_TO, default="back",
                        help="--kidnap: where the camera lands (back)")
    parser.add_argument("--kidnap-back", type=int, default=None, metavar="N",
                        help="--kidnap-to back: after the kidnap frame k shows frame k - N "
                             "of the walk without it; N in [LEN + 1, START + LEN - 1] "
                             "(default START, so START must exceed LEN: the first lit frame "
                             "shows frame LEN's place) or negative: ahead, to a place not "
                             "seen yet")
    parser.add_argument("--movers", type=int, default=0, metavar="N",
                        help="N textured boxes moving independently of the room (0)")
    parser.add_argument("--repeated-texture", action="store_true",
                        help="the wall faced first is one small photo tile repeated")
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
    frames = args.frames
    if frames is None:
        frames = 300 * max(args.laps, 1) if args.motion == "loop" else 300
    return SynthOptions(
        width=width, height=height, frames=frames, fps=args.fps, motion=args.motion,
        seed=args.seed, noise_sigma=args.noise, blur=args.blur,
        exposure_drift=args.exposure_drift, target=args.target,
        objects=not args.no_objects, supersample=args.supersample,
        distortion_model=args.distortion[0], distortion=args.distortion[1],
        jolt_deg=args.jolt_deg, laps=args.laps, blackout=args.blackout, kidnap=args.kidnap,
        kidnap_to=args.kidnap_to, kidnap_back=args.kidnap_back,
        movers=args.movers, repeated_texture=args.repeated_texture,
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
