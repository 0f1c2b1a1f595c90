"""Synthetic monocular sequences with exact ground truth: the in-memory generator and the
writer of a TUM-format folder.

``generate(SynthOptions(...))`` builds a textured room (:mod:`monoslam.tools.io.synth_scene`)
and a camera trajectory (:mod:`monoslam.tools.io.synth_motion`) and returns a
:class:`SyntheticSequence` whose frames are rendered lazily by exact ray casting, at
``supersample`` x the resolution, blurred by a Gaussian optical point-spread function
(``psf_sigma_px``, output pixels; real lenses have one, and without it corner detectors
lock onto pixel centres by up to 0.1 px) and reduced with ``cv2.INTER_AREA``
(antialiasing), then optionally motion-blurred (``blur``: the mean of sub-frame renders
over half the frame interval), exposure-drifted (slow gain and offset) and noised
(Gaussian, seeded per frame). The ground truth pose of a frame is the camera at its
timestamp (the middle of the exposure).

``sensor`` (:class:`~monoslam.tools.io.synth_sensor.SensorOptions`, all off by default, so
a clean camera renders as without it) models the camera honestly: motion blur over an
exposure time, a rolling shutter, light drifts and steps with auto-exposure and gain,
Poisson-Gaussian noise, vignetting, JPEG files and a calibration error; its module
docstring defines each, in the order applied. With a rolling shutter the ground truth is
the camera when the image's centre line was exposed (still the frame's timestamp).
:meth:`SynthOptions.with_realistic_camera` is the ``--sensor realistic`` preset.

The room is 6 x 5 x 3 m (x in [-3, 3], y in [-2.5, 2.5], z in [0, 3], z up). Every motion
starts facing the wall y = 2.5 about 3 m (``forward``: 4 m; ``loop``: 1.7 m, from its
circle of radius 0.8 m about the room centre) away; the camera keeps at least 0.8 m from
the walls and 0.5 m from the box objects (checked; the placement of the target, boxes and
movers is :mod:`monoslam.tools.io.synth_layout`). ``loop`` lasts ``laps`` laps over the
sequence (a lap in about 10 s with 300 frames per lap at 30 fps). The motions ``car`` and
``drone`` leave the room: they have scenes of their own (a town round a ring road, a
hall; :mod:`monoslam.tools.io.synth_places`) and take none of the room's test events
(target, movers, kidnaps, repeated texture).

The camera is a pinhole with fx = fy = 500 * width / 640 and the principal point at the
image centre ((W-1)/2, (H-1)/2 with pixel centres at integers), optionally with any
distortion model of :class:`CameraModel` applied in rendering (each pixel's ray comes from
``CameraModel.unproject``).

With ``target``, a chessboard (9 x 6 squares, a white border one square wide) hangs
centred on the first view's optical axis, fully visible in frame 0; its squares are at
least 0.07 m and at least 16 px wide in frame 0 (0.10 m at 640x480, 0.13 m for
``forward``; larger for smaller images), see ``square_m`` in ``target.yaml``. ``target.yaml``
lists ``pattern_size`` = (cols, rows) = (8, 5) inner corners and ``inner_corners_w``
(40 x 3, row-major from the top-left as seen facing the wall: index = row * 8 + col),
the four outer corners ``corners_w`` (top-left, top-right, bottom-right, bottom-left),
``size_m``, ``square_m`` and ``pattern: chessboard``. To detect it::

    found, px = cv2.findChessboardCorners(gray, (8, 5), flags=cv2.CALIB_CB_ADAPTIVE_THRESH
                                          | cv2.CALIB_CB_NORMALIZE_IMAGE)
    px = cv2.cornerSubPix(gray, px, (5, 5), (-1, -1), criteria)

OpenCV may return the grid in reversed order (starting at the bottom-right); the top-left
square is black and, with 9 x 6 squares, the bottom-right one white, so the colour of the
square diagonally outside the first returned corner tells which order it is (or compare
with the projection of ``inner_corners_w`` under a rough pose).

Test events (each seeded apart from the scene, so the rest of the sequence is the same
with or without it):

- ``blackout = (start, length)``: frames ``start .. start + length - 1`` are black (all
  zeros; a hand over the lens); the ground truth goes on.
- ``kidnap = (start, length)``: those frames are black too, and meanwhile the camera is
  moved. With ``kidnap_to = "back"`` (the default) it is taken back along its own path
  (:class:`Rewound`) by ``kidnap_back`` frames (default ``start``): from the last black
  frame on, frame k is the camera of frame k - ``kidnap_back`` of the motion without the
  kidnap, so the first lit frame ``start + length`` shows the place of frame
  ``start + length - kidnap_back`` (``length`` by default), seen before the lights went
  out; ``kidnap_back`` (the default ``start`` included) must lie in [length + 1,
  start + length - 1] (so that place is one of the lit frames 1 .. start - 1; the
  camera waits there for the last dark frames rather than overshoot it, see
  :class:`Rewound`), or be negative: then the
  camera is taken ahead along its path, to a place not seen yet (with ``loop`` it comes
  back to the mapped part later: a new map, then a return to the old one). With
  ``kidnap_to =
  "across"`` the camera is carried by a half turn about the room's vertical centre line
  (:class:`Kidnapped`), arriving at the last black frame; afterwards it goes on with its
  motion there, facing the other half of the room (a hand-held walk has not seen it). The
  ground truth follows the moved camera.
- ``movers = N``: N floating textured boxes (0.16-0.3 m) that slide sideways (up to
  +-0.8 m, about 0.15 and 0.4 Hz) independently of the room, placed in the first view
  1.3-2.3 m away; their corners are outliers for a static-world filter. They are the last
  N of ``scene.boxes`` (at their t = 0 positions); :meth:`SyntheticSequence.scene_at`
  gives the scene at any time.
- ``repeated_texture``: the wall faced first (y = max) is one photo tile of
  ``REPEAT_PERIOD_M`` repeated, so every corner on it has identical twins.

Files written by :func:`write_sequence`: ``rgb/<t>.png`` (8-bit grey; ``rgb/<t>.jpg``,
the JPEG file itself, with ``sensor.jpeg_quality``), ``rgb.txt``, ``groundtruth.txt`` (TUM,
camera-to-world), ``camera.yaml`` (``CameraModel.to_mapping()`` of the calibration: the
rendering camera, or with a calibration error the camera off by it; with a rolling
shutter its ``rolling_shutter_readout_s``), ``synth.yaml`` (the
options), and ``target.yaml`` with ``target``.
"""

from __future__ import annotations

import dataclasses
import shutil
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import yaml
from monoslam.filters.camera import CameraModel
from monoslam.service.trajectory import Trajectory, write_tum
from monoslam.tools.io.synth_layout import (
    ROOM,
    check_clearance,
    place_target,
    sample_boxes,
    sample_movers,
)
from monoslam.tools.io.synth_motion import (
    ALL_MOTIONS,
    LOOP_LOOK_AHEAD_M,
    LOOP_LOOK_DOWN_M,
    LOOP_RADIUS_M,
    PLACE_MOTIONS,
    CameraMotion,
    Kidnapped,
    Motion,
    MotionStage,
    Mover,
    Rewound,
    loop_lap_period_s,
)
from monoslam.tools.io.synth_places import Place, hall_place, town_place
from monoslam.tools.io.synth_scene import (
    Box,
    ChessboardTarget,
    RayBounds,
    RoomScene,
    build_periodic_scene,
    build_scene,
    image_rois_batch,
)
from monoslam.tools.io.synth_sensor import (
    REALISTIC_DISTORTION,
    ExposureSchedule,
    Illumination,
    SensorOptions,
    auto_exposure_schedule,
    calibrated_camera,
    exposure_offsets_s,
    fixed_schedule,
    jpeg_decode,
    jpeg_encode,
    realistic_sensor,
    row_time_offsets_s,
    sensor_readout,
    vignetting_map,
)
from monoslam.tools.io.synth_vehicles import CarMotion, DroneMotion
from tqdm import tqdm

TARGET_WALL_FACE = 3  # room face y = max (2 * axis 1 + side 1)
EXPOSURE_FRACTION = 0.5  # of the frame interval, for motion blur
_STRIP_ROWS = 48  # rows of the supersampled image cast and shaded at once
_OUTPUT_FILES = ("rgb.txt", "groundtruth.txt", "camera.yaml", "target.yaml", "synth.yaml")
REPEAT_PERIOD_M = 0.15  # of the repeated-texture wall
KIDNAP_TO = ("back", "across")  # where a kidnap takes the camera (module docstring)


def _frame_span(value: tuple[int, int] | None, frames: int, min_length: int,
                first: int) -> bool:
    """A (start, length) event lies inside the sequence (or is None)."""
    if value is None:
        return True
    start, length = value
    return first <= start and length >= min_length and start + length <= frames


@dataclass(frozen=True)
class SynthOptions:
    """What to generate. Sizes in pixels, ``noise_sigma`` in grey levels."""

    width: int = 640
    height: int = 480
    frames: int = 300
    fps: float = 30.0
    motion: str = "smooth"
    seed: int = 0
    noise_sigma: float = 0.0
    blur: bool = False
    exposure_drift: bool = False
    target: bool = False
    objects: bool = True
    supersample: int = 2
    psf_sigma_px: float = 0.5
    distortion_model: str = "none"
    distortion: tuple[float, ...] = ()
    jolt_deg: float | None = None
    laps: int = 2
    blackout: tuple[int, int] | None = None
    kidnap: tuple[int, int] | None = None
    kidnap_to: str = "back"
    kidnap_back: int | None = None
    movers: int = 0
    repeated_texture: bool = False
    sensor: SensorOptions = field(default_factory=SensorOptions)

    def __post_init__(self) -> None:
        if isinstance(self.sensor, Mapping):  # as synth.yaml holds it
            object.__setattr__(self, "sensor", SensorOptions(**self.sensor))
        for name in ("blackout", "kidnap"):
            value = getattr(self, name)
            if value is not None:
                object.__setattr__(self, name, (int(value[0]), int(value[1])))
        jolt_ok = self.jolt_deg is None or (self.motion == "disturbance"
                                           and np.isfinite(self.jolt_deg)
                                           and 0 < self.jolt_deg <= 30)
        checks = [
            ("width", self.width >= 16, "an integer >= 16"),
            ("height", self.height >= 16, "an integer >= 16"),
            ("frames", self.frames >= 1, ">= 1"),
            ("fps", np.isfinite(self.fps) and self.fps > 0, "> 0"),
            ("motion", self.motion in ALL_MOTIONS, f"one of {list(ALL_MOTIONS)}"),
            ("seed", self.seed >= 0, ">= 0"),
            ("noise_sigma", np.isfinite(self.noise_sigma) and self.noise_sigma >= 0, ">= 0"),
            ("supersample", 1 <= self.supersample <= 4, "1..4"),
            ("psf_sigma_px", 0 <= self.psf_sigma_px <= 5, "0..5"),
            ("jolt_deg", jolt_ok, "in (0, 30] degrees per frame, with motion disturbance"),
            ("laps", self.laps >= 1 and (self.motion != "loop" or self.frames / self.fps
                                         > 1.5), ">= 1, with more than 1.5 s of frames"),
            ("blackout", _frame_span(self.blackout, self.frames, 1, 0),
             "START:LEN with LEN >= 1 inside the frames"),
            ("kidnap", _frame_span(self.kidnap, self.frames - 1, 2, 1),
             "START:LEN with START >= 1, LEN >= 2, and a frame after it"),
            ("kidnap_to", self.kidnap_to in KIDNAP_TO and (self.kidnap is not None
                                                           or self.kidnap_to == "back"),
             f"one of {list(KIDNAP_TO)}, and 'across' only with --kidnap"),
            ("kidnap_back", self._kidnap_back_ok(),
             "in [LEN + 1, START + LEN - 1] frames of --kidnap START:LEN, so that the "
             "first lit frame shows a place lit before the dark (or <= -1: ahead), with "
             "kidnap_to back; set --kidnap-back, or a START > LEN"),
            ("movers", 0 <= self.movers <= 4, "0..4"),
            ("blur", not (self.blur and self.sensor.blurs),
             "off with an exposure time (exposure_ms sets the blur)"),
            ("motion", self.motion not in PLACE_MOTIONS or not (
                self.target or self.movers or self.kidnap or self.repeated_texture),
             "a room motion with --target, --movers, --kidnap or --repeated-texture "
             f"(not {list(PLACE_MOTIONS)}: they have scenes of their own)"),
        ]
        fps_ok = bool(np.isfinite(self.fps) and self.fps > 0)
        sensor_checks = self.sensor.check(self.fps) if fps_ok else []
        for name, ok, allowed in checks + sensor_checks:
            if not ok:
                value = getattr(self, name) if hasattr(self, name) else getattr(
                    self.sensor, name)
                shown = repr(value)
                if name == "kidnap_back" and self.kidnap_back is None and self.kidnap:
                    shown = f"the default START = {self.kidnap[0]}"
                raise ValueError(f"synth.{name}: {shown} must be {allowed}")

    def _kidnap_back_ok(self) -> bool:
        """The explicit ``kidnap_back``, or its default ``start`` when a back kidnap is
        given, takes the camera to a place lit before the dark (or ahead)."""
        if self.kidnap_back is None and (self.kidnap is None or self.kidnap_to != "back"):
            return True
        if self.kidnap is None or self.kidnap_to != "back":
            return False
        start, length = self.kidnap
        back = self.kidnap_back_frames()
        return back <= -1 or length + 1 <= back <= start + length - 1

    def kidnap_back_frames(self) -> int:
        """Frames the camera is taken back by a ``kidnap_to = "back"`` kidnap."""
        if self.kidnap is None:
            raise ValueError("synth.kidnap_back: no kidnap")
        return self.kidnap[0] if self.kidnap_back is None else self.kidnap_back

    def camera(self) -> CameraModel:
        """The camera the images are rendered through (see the module docstring)."""
        f = 500.0 * self.width / 640.0
        return CameraModel(self.width, self.height, f, f, (self.width - 1) / 2.0,
                           (self.height - 1) / 2.0, self.distortion_model, self.distortion)

    def with_realistic_camera(self) -> SynthOptions:
        """These options with the ``--sensor realistic`` preset: the sensor of
        :func:`realistic_sensor` (daylight exposure for ``car``) and the lens
        :data:`REALISTIC_DISTORTION`."""
        sensor = realistic_sensor(self.fps, self.width, outdoor=self.motion == "car")
        model, coeffs = REALISTIC_DISTORTION
        return dataclasses.replace(self, sensor=sensor, distortion_model=model,
                                   distortion=coeffs)


def motion_stage(motion: str) -> MotionStage:
    """Start and fixation point of a motion in :data:`ROOM`."""
    look_at = np.array([0.0, ROOM.max_w[1], 1.2])
    if motion == "loop":  # on the loop's circle about the room centre, looking outward
        return MotionStage(np.array([0.0, LOOP_RADIUS_M, 1.4]),
                           np.array([0.0, LOOP_RADIUS_M + LOOP_LOOK_AHEAD_M,
                                     1.4 - LOOP_LOOK_DOWN_M]))
    if motion == "forward":
        start = np.array([0.0, -1.5, 1.4])
        walk = float(ROOM.max_w[1] - 1.1 - start[1])
        return MotionStage(start, look_at, walk)
    return MotionStage(np.array([0.0, -0.6, 1.4]), look_at)


class SyntheticSequence:
    """A rendered sequence with exact ground truth; frames are rendered on demand.

    Attributes:
        options: what was asked for.
        render_camera: the camera the images are rendered through (the truth).
        camera: the camera as calibrated, as ``camera.yaml`` gives it to the filter: the
            rendering camera, or with ``sensor``'s calibration error the camera that
            differs from it by exactly that error (so a run on this object, like a run on
            the written folder, is given the wrong calibration); with a rolling shutter
            it declares the sensor's readout (``rolling_shutter_readout_s``). Geometric
            truth (projections, :meth:`surface_at`) uses ``render_camera``.
        groundtruth: T_w_c at every frame timestamp (with a rolling shutter: when the
            image's centre line was exposed, :mod:`monoslam.tools.io.synth_sensor`).
        scene: the room geometry and textures.
        target: the chessboard, or None.
        motion: the continuous-time trajectory.
        movers: the motions of the last ``len(movers)`` boxes of ``scene``.
        dark_frames: indices of the black frames (blackout and kidnap).
        schedule: per frame exposure time, gain and brightness (the sensor's).
    """

    def __init__(self, options: SynthOptions, camera: CameraModel, motion: Motion,
                 scene: RoomScene, target: ChessboardTarget | None,
                 movers: list[Mover] | None = None) -> None:
        self.options = options
        self.render_camera = camera
        sensor = options.sensor
        calibration_error = (sensor.focal_error != 0 or sensor.k1_error != 0
                             or any(sensor.principal_error_px))
        calibrated = calibrated_camera(camera, sensor) if calibration_error else camera
        # the readout is a datasheet property the filter is told exactly (unlike the
        # intrinsics, it is not estimated by a calibration)
        self.camera = (dataclasses.replace(calibrated,
                                           rolling_shutter_readout_s=sensor.readout_ms / 1000.0)
                       if sensor.rolling else calibrated)
        self.motion = motion
        self.scene = scene
        self.target = target
        self.movers = list(movers or [])
        self._first_mover = len(scene.boxes) - len(self.movers)
        dark: set[int] = set()
        for event in (options.blackout, options.kidnap):
            if event is not None:
                dark.update(range(event[0], event[0] + event[1]))
        self.dark_frames = frozenset(dark)
        self.stamps_s = np.round(np.arange(options.frames) / options.fps, 6)
        self._poses = motion.poses(self.stamps_s)
        self.groundtruth = Trajectory.from_poses(self.stamps_s, self._poses)
        self._camera_ss = camera.scaled(options.supersample)
        self._rays_ss = pixel_rays(self._camera_ss)
        self._ray_bounds = RayBounds.of(self._rays_ss) if camera.has_distortion else None
        self._pixel_rad = 1.0 / self._camera_ss.focal_px
        drift_rng = np.random.default_rng([options.seed, 4242])
        self._drift_phases = drift_rng.uniform(0, 2 * np.pi, 2)
        self.schedule = exposure_schedule(options, self.stamps_s)
        self._vignetting = (vignetting_map(pixel_rays(camera), sensor.vignetting)
                            if sensor.vignetting > 0 else None)

    def __len__(self) -> int:
        return self.options.frames

    def pose(self, index: int) -> np.ndarray:
        """(4, 4) T_w_c of frame ``index``."""
        return np.asarray(self._poses[index].copy())

    def mover_offsets_w(self, t_s: float) -> dict[int, np.ndarray]:
        """Scene box index -> (3,) displacement of each mover at time ``t_s``."""
        return {self._first_mover + k: m.offset_w(np.array([t_s]))[0]
                for k, m in enumerate(self.movers)}

    def scene_at(self, t_s: float) -> RoomScene:
        """The scene with the movers where they are at time ``t_s``."""
        return self.scene.moved(self.mover_offsets_w(t_s)) if self.movers else self.scene

    # ---------------------------------------------------------------- geometry queries
    def depth_along_rays(self, T_w_c: np.ndarray, rays_c: np.ndarray,
                         t_s: float = 0.0) -> np.ndarray:
        """(N,) distance parameter s of the first surface along (N, 3) camera rays
        (p_w = r_w + s R_w_c ray_c; for rays (x, y, 1) the camera-frame depth), with the
        movers at time ``t_s``."""
        return self.scene_at(t_s).depth_along_rays(T_w_c, rays_c)

    def surface_at(self, T_w_c: np.ndarray, uv_px: np.ndarray,
                   t_s: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
        """World points (N, 3) and geometric face ids (N,) seen at (N, 2) pixels of the
        rendering camera from pose T_w_c, movers at time ``t_s`` (face ids as in
        :class:`RoomScene`)."""
        rays, _ = self.render_camera.unproject(
            np.asarray(uv_px, dtype=np.float64).reshape(-1, 2))
        s, face = self.scene_at(t_s).hits(T_w_c, rays)
        return np.asarray(T_w_c[:3, 3] + (s[:, None] * rays) @ T_w_c[:3, :3].T), face

    def point_on_surface(self, T_w_c: np.ndarray, uv_px: np.ndarray,
                         t_s: float = 0.0) -> np.ndarray:
        """(N, 3) world points seen at (N, 2) pixels of the rendering camera from pose
        T_w_c."""
        return self.surface_at(T_w_c, uv_px, t_s)[0]

    # ---------------------------------------------------------------- rendering
    def render(self, index: int) -> np.ndarray:
        """(H, W) uint8 grey image of frame ``index`` (with JPEG compression: the decoded
        JPEG of :meth:`render_jpeg`)."""
        if self.options.sensor.jpeg_quality > 0:
            return jpeg_decode(self.render_jpeg(index))
        return self._render_raw(index)

    def render_jpeg(self, index: int) -> bytes:
        """The JPEG file of frame ``index`` (``sensor.jpeg_quality`` > 0)."""
        quality = self.options.sensor.jpeg_quality
        if quality <= 0:
            raise ValueError("synth.jpeg_quality: this sequence is not JPEG-compressed")
        return jpeg_encode(self._render_raw(index), quality)

    def _render_raw(self, index: int) -> np.ndarray:
        """(H, W) uint8 image of frame ``index`` before any compression."""
        if not 0 <= index < len(self):
            raise IndexError(f"frame {index} outside 0..{len(self) - 1}")
        height, width = self.render_camera.height, self.render_camera.width
        if index in self.dark_frames:
            return np.zeros((height, width), dtype=np.uint8)
        t = float(self.stamps_s[index])
        exposure_s = float(self.schedule.exposure_s[index])
        times = self._exposure_times(index, exposure_s) if exposure_s > 0 else np.array([t])
        acc = None
        if self.options.sensor.rolling:
            for t_sub in times:
                image = self._render_rolling(float(t_sub))
                acc = image if acc is None else acc + image
        else:
            for t_sub, T_w_c in zip(times, self.motion.poses(times)):
                image = self._render_supersampled(T_w_c, self.scene_at(float(t_sub)))
                acc = image if acc is None else acc + image
        assert acc is not None
        acc /= len(times)
        size = (width, height)
        out = cv2.resize(acc, size, interpolation=cv2.INTER_AREA) if acc.shape[::-1] != size \
            else acc
        if self.options.exposure_drift:
            gain, offset = self.exposure(t)
            out = out * gain + offset
        if self.options.noise_sigma > 0:
            rng = np.random.default_rng([self.options.seed, index, 99])
            out = out + rng.normal(0.0, self.options.noise_sigma, out.shape).astype(np.float32)
        if self.options.sensor.changes_pixels:
            out = self._sensor_signal(index, out)
        return np.asarray(np.clip(np.rint(out), 0, 255).astype(np.uint8))

    def _sensor_signal(self, index: int, irradiance: np.ndarray) -> np.ndarray:
        """(H, W) float64 read-out grey levels of frame ``index`` from its (H, W) image at
        the nominal exposure (steps 3-5 of :mod:`monoslam.tools.io.synth_sensor`)."""
        sensor = self.options.sensor
        signal = irradiance.astype(np.float64) * float(self.schedule.brightness[index])
        if self._vignetting is not None:
            signal *= self._vignetting
        rng = np.random.default_rng([self.options.seed, index, 77])
        dn_per_electron = sensor.conversion_gain * float(self.schedule.gain[index])
        return sensor_readout(signal, dn_per_electron, sensor.read_noise_dn, rng)

    def frames(self) -> Iterator[tuple[float, np.ndarray]]:
        """Yield (timestamp_s, (H, W) uint8) for every frame, rendered lazily."""
        for i in range(len(self)):
            yield float(self.stamps_s[i]), self.render(i)

    def exposure(self, t_s: float) -> tuple[float, float]:
        """Slow exposure drift at time t: (gain, offset in grey levels)."""
        a, b = self._drift_phases
        return (1.0 + 0.15 * np.sin(2 * np.pi * t_s / 17.0 + a),
                10.0 * np.sin(2 * np.pi * t_s / 23.0 + b))

    def row_times_s(self, index: int) -> np.ndarray:
        """(H,) exposure centre of each image row of frame ``index`` (all the timestamp
        with a global shutter)."""
        readout_s = self.options.sensor.readout_ms / 1000.0
        return np.asarray(self.stamps_s[index]
                          + row_time_offsets_s(self.render_camera.height, readout_s))

    def _render_supersampled(self, T_w_c: np.ndarray, scene: RoomScene) -> np.ndarray:
        """(H_ss, W_ss) float32 image at the supersampled resolution, cast and shaded in
        strips of rows so that the per-pixel temporaries stay in the CPU cache."""
        rays = self._rays_ss
        h, w = rays.shape[1:]
        d_w = (T_w_c[:3, :3].astype(np.float32) @ rays.reshape(3, -1)).reshape(3, h, w)
        origin = T_w_c[:3, 3].astype(np.float32)
        box_rois, decal_rois = self._rois(scene, T_w_c)
        image: np.ndarray = np.empty((h, w), dtype=np.float32)
        for r0 in range(0, h, _STRIP_ROWS):
            r1 = min(h, r0 + _STRIP_ROWS)
            strip = d_w[:, r0:r1]
            s, face = scene.cast(origin, strip, [_strip_roi(r, r0, r1) for r in box_rois])
            image[r0:r1] = scene.shade(origin, strip, s, face,
                                       [_strip_roi(r, r0, r1) for r in decal_rois],
                                       self._pixel_rad)
        return self._optics(image)

    def _render_rolling(self, t_s: float) -> np.ndarray:
        """Like :meth:`_render_supersampled`, for a rolling shutter centred on ``t_s``:
        output row r (and its supersampled rows) is cast from the camera at
        t_s + offset_r (:func:`row_time_offsets_s`). Movers stand where they are at
        ``t_s`` (their own motion is not rolling-shuttered)."""
        rays = self._rays_ss
        h, w = rays.shape[1:]
        ss = self.options.supersample
        row_t = t_s + row_time_offsets_s(self.render_camera.height,
                                         self.options.sensor.readout_ms / 1000.0)
        poses = self.motion.poses(row_t)
        scene = self.scene_at(t_s)
        # regions over every row's pose: each strip's rows lie within them
        box_rois, decal_rois = self._rois(scene, poses)
        image: np.ndarray = np.empty((h, w), dtype=np.float32)
        for r0 in range(0, h, _STRIP_ROWS):
            r1 = min(h, r0 + _STRIP_ROWS)
            P = poses[np.arange(r0, r1) // ss]
            d_w = np.einsum("rij,jrw->irw", P[:, :3, :3].astype(np.float32), rays[:, r0:r1])
            origin = np.ascontiguousarray(P[:, :3, 3].T.astype(np.float32))[:, :, None]
            s, face = scene.cast(origin, d_w, [_strip_roi(r, r0, r1) for r in box_rois])
            image[r0:r1] = scene.shade(origin, d_w, s, face,
                                       [_strip_roi(r, r0, r1) for r in decal_rois],
                                       self._pixel_rad)
        return self._optics(image)

    def _rois(self, scene: RoomScene, T_w_c: np.ndarray
              ) -> tuple[list[tuple[slice, slice]], list[tuple[slice, slice]]]:
        """Supersampled image regions where each box and each decal can show, from pose
        (4, 4) ``T_w_c`` or from any of (n, 4, 4) (:func:`image_rois_batch`)."""
        def rois(corners: list[np.ndarray]) -> list[tuple[slice, slice]]:
            if not corners:
                return []
            return image_rois_batch(np.stack(corners), T_w_c, self._camera_ss,
                                    rays=self._ray_bounds)
        return (rois([b.corners_w() for b in scene.boxes]),
                rois([d.patch.corners_w() for d in scene.decals]))

    def _optics(self, image: np.ndarray) -> np.ndarray:
        """The lens's Gaussian point-spread function on a supersampled image."""
        if self.options.psf_sigma_px > 0:
            sigma = self.options.psf_sigma_px * self.options.supersample
            image = cv2.GaussianBlur(image, (0, 0), sigma, borderType=cv2.BORDER_REFLECT)
        return np.asarray(image)

    def _exposure_times(self, index: int, exposure_s: float) -> np.ndarray:
        """Sub-frame times over the exposure, centred on the frame's stamp; as many as
        keep consecutive sub-frames within about 0.75 px of image motion."""
        t = float(self.stamps_s[index])
        camera = self.render_camera
        T0, T1 = self.motion.poses(np.array([t - exposure_s / 2, t + exposure_s / 2]))
        grid = np.stack(np.meshgrid(np.linspace(0.1, 0.9, 4) * (camera.width - 1),
                                    np.linspace(0.1, 0.9, 4) * (camera.height - 1)),
                        axis=-1).reshape(-1, 2)
        p_w = self.point_on_surface(self.pose(index), grid, t)
        uv = []
        for T in (T0, T1):
            p_c = (p_w - T[:3, 3]) @ T[:3, :3]
            uv.append(camera.project(p_c)[0])
        shift = float(np.max(np.linalg.norm(uv[1] - uv[0], axis=1)))
        n = int(np.clip(np.ceil(shift / 0.75) + 1, 2, 24))
        return np.asarray(t + exposure_offsets_s(exposure_s, n))


def exposure_schedule(options: SynthOptions, stamps_s: np.ndarray) -> ExposureSchedule:
    """Per-frame exposure of ``options``: the legacy ``blur`` (half the frame interval),
    the sensor's fixed exposure, or its auto-exposure controller under a seeded light."""
    sensor = options.sensor
    if not sensor.auto_exposure:
        exposure_s = (EXPOSURE_FRACTION / options.fps if options.blur
                      else sensor.exposure_ms / 1000.0)
        return fixed_schedule(len(stamps_s), exposure_s)
    light = Illumination.random(np.random.default_rng([options.seed, 3131]))
    longest_ms = sensor.max_exposure_ms or sensor.exposure_ms
    return auto_exposure_schedule(stamps_s, options.fps, light, sensor.exposure_ms / 1000.0,
                                  longest_ms / 1000.0)


def _strip_roi(roi: tuple[slice, slice], r0: int, r1: int) -> tuple[slice, slice]:
    """A full-image (rows, cols) region restricted to rows r0..r1, relative to the strip."""
    start, stop, _ = roi[0].indices(r1)
    return (slice(max(start, r0) - r0, max(min(stop, r1) - r0, 0)), roi[1])


def pixel_rays(camera: CameraModel) -> np.ndarray:
    """(3, H, W) float32 camera-frame rays (x, y, 1) of every pixel centre."""
    u, v = np.meshgrid(np.arange(camera.width, dtype=np.float64),
                       np.arange(camera.height, dtype=np.float64))
    rays, _ = camera.unproject(np.stack([u.ravel(), v.ravel()], axis=1))
    return np.ascontiguousarray(rays.T.reshape(3, camera.height, camera.width),
                                dtype=np.float32)


# -------------------------------------------------------------------- generation
def generate(options: SynthOptions) -> SyntheticSequence:
    """Build the scene and trajectory of ``options`` (nothing is rendered yet).

    Raises:
        ValueError: a motion leaves the room's safe zone, or the target is not fully
            visible in frame 0.
    """
    if options.motion in PLACE_MOTIONS:
        return _generate_in_place(options)
    camera = options.camera()
    duration_s = (options.frames - 1) / options.fps
    motion = camera_motion(options)
    horizon = np.arange(0.0, max(30.0, duration_s) + 0.05, 0.05)
    path_w = motion.poses(horizon)[:, :3, 3]
    check_clearance(path_w[horizon <= duration_s + 0.05], [])

    T0 = motion.poses(np.array([0.0]))[0]
    target = place_target(T0, camera) if options.target else None
    boxes_rng = np.random.default_rng([options.seed, 1234])
    boxes = (sample_boxes(boxes_rng, path_w, T0, camera, target,
                          first_in_view=options.motion != "loop")
             if options.objects else [])
    movers: list[tuple[Box, Mover]] = []
    if options.movers:
        movers_rng = np.random.default_rng([options.seed, 2468])
        movers = sample_movers(movers_rng, options.movers, path_w, horizon, T0, camera,
                               boxes, target)
    decals = []
    if target is not None:
        decals.append((target.decal(), TARGET_WALL_FACE, target.texture()))
    texels_per_m = float(np.clip(camera.fx * options.supersample / 2.5, 40.0, 800.0))
    texture_rng = np.random.default_rng([options.seed, 5678])  # same walls with or without
    repeated = None
    if options.repeated_texture:
        repeated = {TARGET_WALL_FACE: (np.random.default_rng([options.seed, 1357]),
                                       REPEAT_PERIOD_M)}
    scene = build_scene(texture_rng, ROOM, boxes + [b for b, _ in movers], decals,
                        texels_per_m, repeated=repeated)
    seq = SyntheticSequence(options, camera, motion, scene, target, [m for _, m in movers])
    check_clearance(seq.groundtruth.positions_w, boxes)
    if target is not None:
        check_target_visible(seq, target)
    return seq


def _generate_in_place(options: SynthOptions) -> SyntheticSequence:
    """:func:`generate` for the motions with scenes of their own (``car``: the town round
    its ring road; ``drone``: the hall, its boxes clear of the path)."""
    camera = options.camera()
    duration_s = (options.frames - 1) / options.fps
    place_rng = np.random.default_rng([options.seed, 1234])
    motion: CarMotion | DroneMotion
    place: Place
    if options.motion == "car":
        motion = CarMotion(options.seed)
        place = town_place(place_rng, motion.road)
    else:
        motion = DroneMotion(options.seed)
        horizon = np.arange(0.0, max(30.0, duration_s) + 0.05, 0.05)
        place = hall_place(place_rng, motion.poses(horizon)[:, :3, 3])
    scene = build_periodic_scene(np.random.default_rng([options.seed, 5678]), place.room,
                                 place.boxes, place.texels_per_m(camera, options.supersample),
                                 place.period_m, tile_m=place.tile_m, plain=place.plain)
    seq = SyntheticSequence(options, camera, motion, scene, None)
    check_clearance(seq.groundtruth.positions_w, place.boxes, place.room,
                    place.wall_clearance_m, place.object_clearance_m)
    return seq


def camera_motion(options: SynthOptions) -> Motion:
    """The camera trajectory of ``options``: its motion kind on its stage, with the jolt
    magnitude, lap period and kidnap applied."""
    duration_s = (options.frames - 1) / options.fps
    peak_rate = (None if options.jolt_deg is None
                 else float(np.radians(options.jolt_deg)) * options.fps)
    lap_s = loop_lap_period_s(duration_s, options.laps) if options.motion == "loop" else 10.0
    motion: Motion = CameraMotion(options.motion, motion_stage(options.motion), options.seed,
                                  jolt_peak_rate_radps=peak_rate, lap_period_s=lap_s)
    if options.kidnap is not None:
        start, length = options.kidnap
        t0_s, t1_s = start / options.fps, (start + length - 1) / options.fps
        if options.kidnap_to == "across":
            centre = 0.5 * (ROOM.min_w + ROOM.max_w)
            motion = Kidnapped(motion, t0_s, t1_s, centre)
        else:
            motion = Rewound(motion, t0_s, t1_s, options.kidnap_back_frames() / options.fps)
    return motion


def check_target_visible(seq: SyntheticSequence, target: ChessboardTarget,
                         margin_px: float = 4.0) -> None:
    """Raise ValueError unless the whole target sheet is unoccluded inside frame 0."""
    T0 = seq.pose(0)
    sheet = target.decal()
    u, v = np.meshgrid(np.linspace(0, sheet.width_m, 9), np.linspace(0, sheet.height_m, 7))
    p_w = sheet.point_w(u.ravel(), v.ravel())
    p_c = (p_w - T0[:3, 3]) @ T0[:3, :3]
    uv, _ = seq.render_camera.project(p_c)
    seen = seq.point_on_surface(T0, uv)
    if (np.any(p_c[:, 2] <= 0) or not np.all(seq.render_camera.in_image(uv, margin_px))
            or np.max(np.linalg.norm(seen - p_w, axis=1)) > 1e-4):
        raise ValueError("the target is not fully visible in frame 0")


# -------------------------------------------------------------------- writing
WRITTEN_FORMAT = 2
"""Version of what :func:`write_sequence` writes beside the images (camera.yaml's keys,
the ground truth, target.yaml). A folder cache keyed by the options alone would hand back
an older sequence's files after a change here; keys include this number, which changes
with any such change."""


def write_sequence(seq: SyntheticSequence, out_dir: str | Path, progress: bool = True,
                   overwrite: bool = False) -> Path:
    """Render every frame and write the TUM-format folder of the module docstring.

    Args:
        overwrite: replace a previous ``monoslam synth`` output in ``out_dir``; without it
            a non-empty ``out_dir`` is an error.
    Returns:
        The folder.
    """
    out = Path(out_dir)
    if out.exists() and any(out.iterdir()):
        if not overwrite:
            raise ValueError(f"{out}: folder is not empty (use --force to replace a previous "
                             "synthetic sequence)")
        if not (out / "synth.yaml").is_file():
            raise ValueError(f"{out}: not a monoslam synth folder; refusing to replace it")
        shutil.rmtree(out / "rgb", ignore_errors=True)
        for name in _OUTPUT_FILES:
            (out / name).unlink(missing_ok=True)
    (out / "rgb").mkdir(parents=True, exist_ok=True)
    lines = ["# grey images rendered by monoslam synth", "# timestamp filename"]
    jpeg = seq.options.sensor.jpeg_quality > 0
    for index in tqdm(range(len(seq)), disable=not progress, unit="frame", desc="synth"):
        t = float(seq.stamps_s[index])
        name = f"rgb/{t:.6f}.{'jpg' if jpeg else 'png'}"
        if jpeg:  # the JPEG file itself: what a reader decodes is what render() returns
            (out / name).write_bytes(seq.render_jpeg(index))
        elif not cv2.imwrite(str(out / name), seq.render(index),
                             [cv2.IMWRITE_PNG_COMPRESSION, 1]):
            raise OSError(f"{out / name}: cannot write image")
        lines.append(f"{t:.6f} {name}")
    (out / "rgb.txt").write_text("\n".join(lines) + "\n")
    write_tum(out / "groundtruth.txt", seq.groundtruth)
    _write_yaml(out / "camera.yaml", seq.camera.to_mapping())
    _write_yaml(out / "synth.yaml", _options_mapping(seq.options))
    if seq.target is not None:
        _write_yaml(out / "target.yaml", seq.target.to_mapping())
    return out


def _options_mapping(options: SynthOptions) -> dict[str, Any]:
    def plain(value: Any) -> Any:
        if isinstance(value, dict):
            return {k: plain(v) for k, v in value.items()}
        return list(value) if isinstance(value, tuple) else value

    return {k: plain(v) for k, v in dataclasses.asdict(options).items()}


def _write_yaml(path: Path, data: dict[str, Any]) -> None:
    path.write_text(yaml.safe_dump(data, sort_keys=False, default_flow_style=None))

