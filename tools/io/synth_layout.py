"""Where things go in the synthetic room: the clearance check of a camera path, the
chessboard target on the wall faced first, the box objects on the floor and the sliding
movers, each placed clear of the camera path (:mod:`monoslam.tools.io.synth` uses them;
the room is 6 x 5 x 3 m, x in [-3, 3], y in [-2.5, 2.5], z in [0, 3], z up)."""

from __future__ import annotations

import dataclasses

import numpy as np
from monoslam.filters.camera import CameraModel
from monoslam.tools.io.synth_motion import Mover
from monoslam.tools.io.synth_scene import Box, ChessboardTarget

ROOM = Box(np.array([-3.0, -2.5, 0.0]), np.array([3.0, 2.5, 3.0]))
WALL_CLEARANCE_M = 0.8
OBJECT_CLEARANCE_M = 0.5
MOVER_AMPLITUDE_M = 0.4  # sideways travel of a mover: within +-2x this
MOVER_HALF_SIZE_M = (0.08, 0.15)  # range of a mover's half extent along each axis
MOVER_DEPTH_M = (1.3, 2.3)  # range of a mover's distance in the first view


def check_clearance(positions_w: np.ndarray, boxes: list[Box], room: Box = ROOM,
                    wall_m: float = WALL_CLEARANCE_M, object_m: float = OBJECT_CLEARANCE_M
                    ) -> None:
    """Raise ValueError when a (N, 3) camera position is nearer than the clearances to a
    wall, floor, ceiling or box."""
    wall = float(room.inner_clearance_w(positions_w).min())
    if wall < wall_m:
        raise ValueError(f"synthetic camera comes {wall:.2f} m from a wall "
                         f"(minimum {wall_m} m)")
    for box in boxes:
        gap = float(box.distance_w(positions_w).min())
        if gap < object_m:
            raise ValueError(f"synthetic camera comes {gap:.2f} m from an object")


def place_target(T_w_c0: np.ndarray, camera: CameraModel,
                 square_px: float = 16.0) -> ChessboardTarget:
    """A chessboard on the wall y = max, centred where the optical axis of the first pose
    meets it, upright (rows along +x, columns down -z), with squares of at least 0.07 m
    and ``square_px`` pixels in the first frame (rounded up to whole cm), at most 0.25 m
    (tiny images get a target too small to detect, rather than none)."""
    r, z_axis = T_w_c0[:3, 3], T_w_c0[:3, 2]
    s = (ROOM.max_w[1] - r[1]) / z_axis[1]
    centre = r + s * z_axis
    square_m = float(np.clip(np.ceil(100.0 * square_px * s / camera.fx) / 100.0, 0.07, 0.25))
    right, down = np.array([1.0, 0.0, 0.0]), np.array([0.0, 0.0, -1.0])
    board = ChessboardTarget(centre, right, down, square_m=square_m)
    w, h = board.size_m
    board = dataclasses.replace(board, origin_w=centre - 0.5 * w * right - 0.5 * h * down)
    sheet = board.decal().corners_w()
    if np.any(sheet < ROOM.min_w) or np.any(sheet > ROOM.max_w):
        raise ValueError(f"a {w:.2f} x {h:.2f} m target does not fit on the wall")
    return board


def sample_boxes(rng: np.random.Generator, path_w: np.ndarray, T_w_c0: np.ndarray,
                 camera: CameraModel, target: ChessboardTarget | None,
                 count: int = 3, tries: int = 2000, first_in_view: bool = True) -> list[Box]:
    """Up to ``count`` boxes standing on the floor, clear of the camera path (N, 3) by
    OBJECT_CLEARANCE_M + 0.1 m, apart from each other, never between the first camera and
    the target, with ``first_in_view`` the first of them in view of the first frame
    (depth variety; the loop, which looks around the whole room, does without: from its
    circle no floor-standing box fits in the first view)."""
    boxes: list[Box] = []
    sight_lines = None
    if target is not None:
        sheet = target.decal()
        u, v = np.meshgrid(np.linspace(0, sheet.width_m, 7), np.linspace(0, sheet.height_m, 5))
        sight_lines = sheet.point_w(u.ravel(), v.ravel())
    margin = 0.05
    for _ in range(tries):
        if len(boxes) == count:
            break
        half = np.array([rng.uniform(0.2, 0.45), rng.uniform(0.2, 0.45)])
        height = rng.uniform(0.4, 1.3)
        centre = rng.uniform(ROOM.min_w[:2] + half + margin, ROOM.max_w[:2] - half - margin)
        box = Box(np.array([*(centre - half), 0.0]), np.array([*(centre + half), height]))
        if box.distance_w(path_w).min() < OBJECT_CLEARANCE_M + 0.1:
            continue
        if any(_boxes_overlap(box, other, 0.3) for other in boxes):
            continue
        if sight_lines is not None and segments_hit_box(T_w_c0[:3, 3], sight_lines, box):
            continue
        if first_in_view and not boxes and not _in_view(box, T_w_c0, camera):
            continue
        boxes.append(box)
    return boxes


def sample_movers(rng: np.random.Generator, count: int, path_w: np.ndarray,
                  horizon_s: np.ndarray, T_w_c0: np.ndarray, camera: CameraModel,
                  boxes: list[Box], target: ChessboardTarget | None,
                  tries: int = 4000) -> list[tuple[Box, Mover]]:
    """``count`` floating boxes in the first view (centre 1.3-2.3 m along a ray through
    the central 60 % of frame 0), each sliding sideways (:class:`Mover`), whose swept
    volume over ``horizon_s`` (camera path (N, 3) ``path_w`` at those times) keeps
    OBJECT_CLEARANCE_M + 0.1 m from the camera path, 0.05 m inside the room, 0.1 m from
    the static boxes and the other movers, and never hides the target in frame 0.

    Raises:
        ValueError: they cannot all be placed.
    """
    out: list[tuple[Box, Mover]] = []
    swept: list[Box] = []
    side_w = T_w_c0[:3, 0] * np.array([1.0, 1.0, 0.0])
    side_w /= np.linalg.norm(side_w)
    target_sheet = None
    if target is not None:
        sheet = target.decal()
        u, v = np.meshgrid(np.linspace(0, sheet.width_m, 7), np.linspace(0, sheet.height_m, 5))
        target_sheet = sheet.point_w(u.ravel(), v.ravel())
    for _ in range(tries):
        if len(out) == count:
            return out
        uv = np.array([[rng.uniform(0.2, 0.8) * (camera.width - 1),
                        rng.uniform(0.2, 0.8) * (camera.height - 1)]])
        ray_c, _ = camera.unproject(uv)
        centre = T_w_c0[:3, 3] + T_w_c0[:3, :3] @ (ray_c[0] * rng.uniform(*MOVER_DEPTH_M))
        half = rng.uniform(*MOVER_HALF_SIZE_M, 3)
        direction = side_w + rng.normal(0.0, 0.2, 3) * np.array([1.0, 1.0, 0.3])
        mover = Mover.random(rng, direction / np.linalg.norm(direction), MOVER_AMPLITUDE_M)
        box = Box(centre - half, centre + half)
        offsets = mover.offset_w(horizon_s)
        hull = Box(box.min_w + offsets.min(axis=0), box.max_w + offsets.max(axis=0))
        if np.any(hull.min_w < ROOM.min_w + 0.05) or np.any(hull.max_w > ROOM.max_w - 0.05):
            continue
        if hull.distance_w(path_w).min() < OBJECT_CLEARANCE_M + 0.1:
            continue
        if any(_boxes_overlap_3d(hull, other, 0.1) for other in boxes + swept):
            continue
        if target_sheet is not None and segments_hit_box(T_w_c0[:3, 3], target_sheet, box):
            continue
        out.append((box, mover))
        swept.append(hull)
    raise ValueError(f"could not place {count} movers clear of the camera path "
                     f"(placed {len(out)})")


def _boxes_overlap_3d(a: Box, b: Box, gap_m: float) -> bool:
    return bool(np.all(a.min_w - gap_m < b.max_w) and np.all(b.min_w - gap_m < a.max_w))


def _boxes_overlap(a: Box, b: Box, gap_m: float) -> bool:
    return bool(np.all(a.min_w[:2] - gap_m < b.max_w[:2]) and
                np.all(b.min_w[:2] - gap_m < a.max_w[:2]))


def _in_view(box: Box, T_w_c: np.ndarray, camera: CameraModel) -> bool:
    """The box's centre projects into the central 70% of the image."""
    centre = 0.5 * (box.min_w + box.max_w)
    p_c = (centre - T_w_c[:3, 3]) @ T_w_c[:3, :3]
    if p_c[2] <= 0.5:
        return False
    uv, _ = camera.project(p_c[None])
    margin = 0.15 * min(camera.width, camera.height)
    return bool(camera.in_image(uv, margin)[0])


def segments_hit_box(origin_w: np.ndarray, ends_w: np.ndarray, box: Box) -> bool:
    """Whether any segment from (3,) ``origin_w`` to one of (N, 3) ``ends_w`` crosses the
    box (slab test with the segment parameter in [0, 1])."""
    d = ends_w - origin_w
    with np.errstate(divide="ignore", invalid="ignore"):
        a = (box.min_w - origin_w) / d
        b = (box.max_w - origin_w) / d
    near = np.nanmax(np.minimum(a, b), axis=1)
    far = np.nanmin(np.maximum(a, b), axis=1)
    return bool(np.any((near <= far) & (far >= 0) & (near <= 1)))
