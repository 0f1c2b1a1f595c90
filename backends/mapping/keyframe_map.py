"""The keyframe map: keyframes with ORB features, 3D points, covisibility, culling.

Built while the EKF tracks (Mur-Artal et al., ORB-SLAM, T-RO 2015, is the model):

- a keyframe keeps its pose (a Sim(3) ``S_w_c``: scale 1 and the EKF's ``T_w_c`` until a
  loop correction moves it; the raw EKF pose stays in ``T_w_c_ekf``), its ORB keypoints
  and descriptors, the map point each keypoint observes (or -1), and its bag of words;
- points come from two sources: the EKF's well-converged features (a keypoint is placed at
  each measured feature, and the point follows the filter's latest estimate) and ORB
  matches with the ``triangulation.neighbours`` most covisible keyframes, triangulated from
  the two poses (parallax, positive depth and reprojection checks), so the map is much
  denser than the EKF state; a match to a keypoint that already has a point adds an
  observation of it instead;
- covisibility: two keyframes are covisible when they observe common points (the count is
  the edge weight), computed from the points' observations;
- culling (bounded memory): a keyframe whose points are ``cull_redundancy`` (90 %) seen by
  at least three other keyframes is redundant and removed (ORB-SLAM's rule), checked among
  the new keyframe's covisible ones; beyond ``max_keyframes`` the most redundant old one
  goes. The first keyframe of each segment and keyframes in a loop constraint stay.

Segments: a keyframe belongs to the EKF map it was built in. When the front end falls back
to a new map (new scale) the next keyframes start a new segment; a relocalisation puts them
back in the segment of the keyframe that was recognised. Triangulation and loops stay
within a segment; relocalisation searches every segment.

The map's world frame: everything the front end gives (poses, EKF points) passes through
``ekf_to_map`` (a Sim(3), identity until a loop correction; see
:mod:`monoslam.backends.mapping.engine`).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from monoslam.filters.camera import CameraModel
from monoslam.filters.sim3 import Sim3

from .config import KeyframeMapConfig
from .geometry import project_xy, ray_angle_deg, triangulate
from .orb_features import ImageFeatures, match_descriptors
from .vocabulary import Vocabulary

_MAX_REFINE_VIEWS = 8


@dataclass
class MapKeyframe:
    """One keyframe (mutable: points attach, poses move on loop correction).

    Attributes:
        kf_id: id in the map (increasing, never reused).
        frame_index, timestamp_s: of the front end's frame.
        S_w_c: Sim(3) camera-to-world pose in the map frame.
        T_w_c_ekf: (4, 4) the pose the EKF reported (its own frame).
        features: ORB keypoints (N).
        point_ids: (N,) int64 map point observed by each keypoint, -1 for none.
        segment: the EKF map it was built in.
        bow: (K,) bag of words, or None before the vocabulary exists.
    """

    kf_id: int
    frame_index: int
    timestamp_s: float
    S_w_c: Sim3
    T_w_c_ekf: np.ndarray
    features: ImageFeatures
    point_ids: np.ndarray
    segment: int
    bow: np.ndarray | None = None

    def __post_init__(self) -> None:
        self.set_pose(self.S_w_c)

    def set_pose(self, S_w_c: Sim3) -> None:
        """Move the keyframe; ``T_w_c`` (4, 4, rigid part) and ``P_c_w`` (3, 4, world to
        camera projection on normalised coordinates) follow."""
        self.S_w_c = S_w_c
        self.T_w_c = S_w_c.pose()
        R = self.T_w_c[:3, :3]
        self.P_c_w = np.hstack([R.T, (-R.T @ self.T_w_c[:3, 3])[:, None]])


@dataclass
class MapPoint:
    """A 3D point. ``observations``: {kf_id: keypoint index}; ``ekf_id``: the EKF
    feature it follows (-1 for a triangulated point); ``sigma``: std, map units."""

    point_id: int
    p_w: np.ndarray
    sigma: float
    observations: dict[int, int] = field(default_factory=dict)
    ekf_id: int = -1


@dataclass(frozen=True)
class KeyframeInput:
    """What the map needs of one front-end frame (all in the EKF's frame).

    Attributes:
        frame_index, timestamp_s: the frame.
        T_w_c: (4, 4) EKF pose.
        gray: (H, W) uint8 image.
        ekf_ids: (M,) measured EKF feature ids; ekf_uv_px: (M, 2) their pixels;
        ekf_p_w: (M, 3) their positions; ekf_sigma: (M,) largest position std.
        restart: "" (same EKF map as the last keyframe), "new_map" (the front end started
            a new map since) or "relocalised" (it relocalised in this map since).
        ekf_frame: the version of the EKF's world frame the pose and points are in
            (``backends/mapping/ekf_frames.py``; 0 until the front end is first re-anchored).
    """

    frame_index: int
    timestamp_s: float
    T_w_c: np.ndarray
    gray: np.ndarray
    ekf_ids: np.ndarray
    ekf_uv_px: np.ndarray
    ekf_p_w: np.ndarray
    ekf_sigma: np.ndarray
    restart: str = ""
    ekf_frame: int = 0


class KeyframeMap:
    """Keyframes and points of one camera (see the module docstring)."""

    def __init__(self, camera: CameraModel, config: KeyframeMapConfig) -> None:
        self.camera = camera
        self.config = config
        self.keyframes: dict[int, MapKeyframe] = {}
        self.points: dict[int, MapPoint] = {}
        self.vocabulary: Vocabulary | None = None
        self.protected: set[int] = set()  # keyframes in loop constraints
        self._ekf_points: dict[tuple[int, int], int] = {}
        self._next_kf = 0
        self._next_point = 0
        self._trained_at = 0
        self._dirty: set[int] = set()
        self.n_culled = 0

    # ------------------------------------------------------------------ queries
    def __len__(self) -> int:
        return len(self.keyframes)

    def next_segment(self) -> int:
        """The id a new segment takes (one more than any keyframe's)."""
        return 1 + max((kf.segment for kf in self.keyframes.values()), default=-1)

    def latest(self, segment: int | None = None) -> MapKeyframe | None:
        """The newest keyframe (of ``segment``, when given), or None."""
        kfs = [kf for kf in self.keyframes.values() if segment is None or kf.segment == segment]
        return max(kfs, key=lambda k: k.kf_id) if kfs else None

    def covisibility(self, kf_id: int) -> dict[int, int]:
        """{other keyframe: number of points both observe}."""
        counts: dict[int, int] = {}
        for pid in self.keyframes[kf_id].point_ids:
            if pid < 0:
                continue
            for other in self.points[int(pid)].observations:
                if other != kf_id:
                    counts[other] = counts.get(other, 0) + 1
        return counts

    def best_covisible(self, kf_id: int, n: int, same_segment: bool = True) -> list[int]:
        """Up to ``n`` keyframe ids sharing most points with ``kf_id`` (ties: newest
        first), of its segment only by default."""
        seg = self.keyframes[kf_id].segment
        cov = self.covisibility(kf_id)
        ranked = sorted(cov, key=lambda k: (-cov[k], -k))
        if same_segment:
            ranked = [k for k in ranked if self.keyframes[k].segment == seg]
        return ranked[:n]

    def local_rows(self, kf_ids: list[int]) -> tuple[np.ndarray, np.ndarray]:
        """One descriptor per map point seen by ``kf_ids``: (R, 32) uint8 and (R,) int64
        point ids; a point seen by several of them takes the descriptor of the first
        keyframe in the list that sees it."""
        desc, pids = [], []
        for k in kf_ids:
            kf = self.keyframes[k]
            has = kf.point_ids >= 0
            desc.append(kf.features.descriptors[has])
            pids.append(kf.point_ids[has])
        if not desc:
            return np.zeros((0, 32), np.uint8), np.zeros(0, np.int64)
        all_pids = np.concatenate(pids)
        _, first = np.unique(all_pids, return_index=True)
        first = np.sort(first)
        return np.ascontiguousarray(np.concatenate(desc)[first]), all_pids[first]

    def point_positions(self, point_ids: np.ndarray) -> np.ndarray:
        """(K, 3) map-frame positions of the (K,) point ids."""
        return np.array([self.points[int(p)].p_w for p in point_ids]).reshape(-1, 3)

    def bow_database(self) -> tuple[np.ndarray, np.ndarray]:
        """(M,) keyframe ids and (M, K) bags of words of the keyframes that have one."""
        ids = [k for k, kf in self.keyframes.items() if kf.bow is not None]
        if not ids or self.vocabulary is None:
            return np.zeros(0, int), np.zeros((0, 0))
        return np.array(ids), np.stack([self.keyframes[k].bow for k in ids])  # type: ignore

    # ------------------------------------------------------------------ building
    def new_point(self, p_w: np.ndarray, sigma: float, ekf_id: int = -1) -> MapPoint:
        """A point at the (3,) map-frame ``p_w`` with std ``sigma`` (map units), following
        EKF feature ``ekf_id`` (-1: triangulated), without observations yet."""
        point = MapPoint(self._next_point, np.asarray(p_w, dtype=np.float64).copy(),
                         float(sigma), {}, ekf_id)
        self.points[point.point_id] = point
        self._next_point += 1
        return point

    def attach(self, kf: MapKeyframe, index: int, point: MapPoint) -> bool:
        """Keypoint ``index`` of ``kf`` observes ``point`` (False when either is taken)."""
        if kf.point_ids[index] >= 0 or kf.kf_id in point.observations:
            return False
        kf.point_ids[index] = point.point_id
        point.observations[kf.kf_id] = index
        if point.ekf_id < 0 and len(point.observations) > 2:
            self._dirty.add(point.point_id)
        return True

    def insert(self, inp: KeyframeInput, features: ImageFeatures, S_w_c: Sim3,
               segment: int, ekf_to_map: Sim3) -> MapKeyframe:
        """Add a keyframe: EKF points, matches to covisible keyframes, triangulation, bag
        of words, vocabulary (re)training, culling. ``S_w_c`` and the EKF points are mapped
        into the map frame by the caller's ``ekf_to_map``."""
        kf = MapKeyframe(self._next_kf, inp.frame_index, inp.timestamp_s, S_w_c,
                         np.asarray(inp.T_w_c, dtype=np.float64).copy(), features,
                         np.full(len(features), -1, dtype=np.int64), segment)
        self._next_kf += 1
        neighbours = self._neighbours_for(segment)
        self.keyframes[kf.kf_id] = kf
        self._add_ekf_points(kf, inp, ekf_to_map)
        for other in neighbours:
            self._match_and_triangulate(kf, self.keyframes[other])
        self._refine_dirty()
        self._update_vocabulary(kf)
        self._cull(kf)
        return kf

    def _neighbours_for(self, segment: int) -> list[int]:
        """Keyframes a new one is matched with: the segment's ``neighbours`` newest (the
        older of them give the parallax) and the newest one's most covisible."""
        n = self.config.triangulation.neighbours
        recent = sorted((k for k, kf in self.keyframes.items() if kf.segment == segment),
                        reverse=True)[:n]
        out = list(recent)
        if recent:
            for k in self.best_covisible(recent[0], n):
                if k not in out:
                    out.append(k)
        return out

    def _add_ekf_points(self, kf: MapKeyframe, inp: KeyframeInput, ekf_to_map: Sim3) -> None:
        cfg = self.config.triangulation
        by_id = {int(i): n for n, i in enumerate(inp.ekf_ids)}
        c = kf.S_w_c.t
        for idx in np.flatnonzero(kf.features.ekf_ids >= 0):
            fid = int(kf.features.ekf_ids[idx])
            n = by_id.get(fid)
            if n is None:
                continue
            p_w = ekf_to_map.apply(inp.ekf_p_w[n])
            sigma = float(inp.ekf_sigma[n]) * ekf_to_map.s
            depth = float(np.linalg.norm(p_w - c))
            good = np.isfinite(sigma) and sigma <= cfg.ekf_max_rel_sigma * depth
            key = (kf.segment, fid)
            pid = self._ekf_points.get(key)
            if pid is not None and pid in self.points:
                point = self.points[pid]
                if good:
                    point.p_w, point.sigma = p_w, sigma
                self.attach(kf, int(idx), point)
            elif good:
                point = self.new_point(p_w, sigma, fid)
                self._ekf_points[key] = point.point_id
                self.attach(kf, int(idx), point)

    def _match_and_triangulate(self, kf: MapKeyframe, other: MapKeyframe) -> None:
        cfg = self.config.triangulation
        free = np.flatnonzero(kf.point_ids < 0)
        if free.size == 0:
            return
        qi, ti = match_descriptors(kf.features.descriptors[free], other.features.descriptors,
                                   cfg.max_hamming, cfg.ratio)
        qi = free[qi]
        f = self.camera.fx
        pending_q, pending_t = [], []
        for i, j in zip(qi, ti):
            pid = int(other.point_ids[j])
            if pid >= 0:
                point = self.points[pid]
                xy, z = project_xy(kf.T_w_c, point.p_w[None])
                err = float(np.linalg.norm(xy[0] - kf.features.xy_n[i])) * f
                if z[0] > 0 and err <= 2 * cfg.max_reprojection_px:
                    self.attach(kf, int(i), point)
            else:
                pending_q.append(int(i))
                pending_t.append(int(j))
        if not pending_q:
            return
        q, t = np.array(pending_q), np.array(pending_t)
        p_w = triangulate(kf.features.xy_n[q], other.features.xy_n[t], kf.T_w_c, other.T_w_c)
        ok = np.all(np.isfinite(p_w), axis=1)
        ok &= ray_angle_deg(p_w, kf.S_w_c.t, other.S_w_c.t) >= cfg.min_parallax_deg
        depth = np.zeros(len(q))
        for pose, xy_obs in ((kf.T_w_c, kf.features.xy_n[q]),
                             (other.T_w_c, other.features.xy_n[t])):
            xy, z = project_xy(pose, p_w)
            ok &= z > 0
            ok &= np.linalg.norm(xy - xy_obs, axis=1) * f <= cfg.max_reprojection_px
            depth = np.maximum(depth, z)
        for n in np.flatnonzero(ok):
            if kf.point_ids[q[n]] >= 0 or other.point_ids[t[n]] >= 0:
                continue
            # depth std of a two-view point: about depth^2 / (baseline f) per pixel
            baseline = float(np.linalg.norm(kf.S_w_c.t - other.S_w_c.t))
            sigma = depth[n] ** 2 / max(baseline * f, 1e-9)
            point = self.new_point(p_w[n], sigma)
            self.attach(kf, int(q[n]), point)
            self.attach(other, int(t[n]), point)

    def _refine_dirty(self) -> None:
        """Re-triangulate the triangulated points that gained observations from all their
        views (a two-view point at small parallax is poor in depth; every further view
        improves it); kept only when every view reprojects within the bound. Points seen
        more than ``_MAX_REFINE_VIEWS`` times are settled and left alone."""
        cfg = self.config.triangulation
        f = self.camera.fx
        for pid in self._dirty:
            point = self.points.get(pid)
            if point is None or len(point.observations) > _MAX_REFINE_VIEWS:
                continue
            views = [(self.keyframes[k], i) for k, i in point.observations.items()]
            P = np.stack([kf.P_c_w for kf, _ in views])            # (V, 3, 4)
            xys = np.array([kf.features.xy_n[i] for kf, i in views])  # (V, 2)
            A = np.concatenate([xys[:, :1] * P[:, 2] - P[:, 0], xys[:, 1:] * P[:, 2] - P[:, 1]])
            X = np.linalg.svd(A)[2][-1]
            if abs(X[3]) < 1e-12:
                continue
            p_w = X[:3] / X[3]
            p_c = P[:, :, :3] @ p_w + P[:, :, 3]                     # (V, 3)
            if np.any(p_c[:, 2] <= 0):
                continue
            err = np.linalg.norm(p_c[:, :2] / p_c[:, 2:] - xys, axis=1) * f
            if np.any(err > cfg.max_reprojection_px):
                continue
            centres = np.array([kf.T_w_c[:3, 3] for kf, _ in views])
            baseline = float(np.max(np.linalg.norm(centres - centres[0], axis=1)))
            depth = float(np.linalg.norm(p_w - centres[0]))
            point.p_w = p_w
            point.sigma = min(point.sigma, depth**2 / max(baseline * f, 1e-9))
        self._dirty.clear()

    # ------------------------------------------------------------------ vocabulary
    def _update_vocabulary(self, kf: MapKeyframe) -> None:
        cfg = self.config
        n = len(self.keyframes)
        retrain = (n >= cfg.vocabulary_min_keyframes
                   and (self.vocabulary is None
                        or (n >= cfg.vocabulary_retrain_growth * self._trained_at
                            and n <= cfg.vocabulary_max_keyframes)))
        if retrain:
            self.train_vocabulary()
        elif self.vocabulary is not None:
            kf.bow = self.vocabulary.transform(kf.features.descriptors)[0]

    def train_vocabulary(self) -> None:
        """Train the words from every keyframe and recompute every bag of words."""
        descs = [kf.features.descriptors for kf in self.keyframes.values()]
        self.vocabulary = Vocabulary.train(descs, self.config.vocabulary_words, seed=0)
        self._trained_at = len(self.keyframes)
        for other in self.keyframes.values():
            other.bow = self.vocabulary.transform(other.features.descriptors)[0]

    # ------------------------------------------------------------------ culling
    def _redundancy(self, kf_id: int) -> float:
        kf = self.keyframes[kf_id]
        pids = kf.point_ids[kf.point_ids >= 0]
        if pids.size == 0:
            return 1.0
        seen = sum(1 for p in pids if len(self.points[int(p)].observations) >= 4)
        return seen / pids.size

    def _cullable(self, kf_id: int, newest: int) -> bool:
        kf = self.keyframes[kf_id]
        if kf_id == newest or kf_id in self.protected:
            return False
        first = min(k for k, o in self.keyframes.items() if o.segment == kf.segment)
        return kf_id != first

    def _cull(self, newest: MapKeyframe) -> None:
        thr = self.config.cull_redundancy
        if thr > 0:
            for k in self.best_covisible(newest.kf_id, 20):
                if self._cullable(k, newest.kf_id) and self._redundancy(k) >= thr:
                    self.remove_keyframe(k)
        while len(self.keyframes) > self.config.max_keyframes:
            options = [k for k in self.keyframes if self._cullable(k, newest.kf_id)]
            if not options:
                break
            self.remove_keyframe(max(options, key=lambda k: (self._redundancy(k), -k)))

    def remove_keyframe(self, kf_id: int) -> None:
        """Drop a keyframe and its observations; points left with none (triangulated ones:
        with fewer than two) go too."""
        kf = self.keyframes.pop(kf_id)
        self.n_culled += 1
        for pid in kf.point_ids[kf.point_ids >= 0]:
            point = self.points.get(int(pid))
            if point is None:
                continue
            point.observations.pop(kf_id, None)
            if not point.observations or (point.ekf_id < 0 and len(point.observations) < 2):
                self.remove_point(point.point_id)

    def detach(self, kf_id: int, pid: int) -> None:
        """Keyframe ``kf_id`` no longer observes point ``pid`` (an outlier of a bundle
        adjustment); a point left with no view (triangulated: fewer than two) goes."""
        point = self.points.get(pid)
        if point is None or kf_id not in point.observations:
            return
        idx = point.observations.pop(kf_id)
        if kf_id in self.keyframes:
            self.keyframes[kf_id].point_ids[idx] = -1
        if not point.observations or (point.ekf_id < 0 and len(point.observations) < 2):
            self.remove_point(pid)

    def remove_point(self, pid: int) -> None:
        """Drop a point; the keypoints that observed it get -1."""
        point = self.points.pop(pid)
        for k, idx in point.observations.items():
            if k in self.keyframes:
                self.keyframes[k].point_ids[idx] = -1
        if point.ekf_id >= 0:
            for key, value in list(self._ekf_points.items()):
                if value == pid:
                    del self._ekf_points[key]

    def merge_points(self, keep: int, drop: int) -> None:
        """Point ``drop`` is the same as ``keep`` (a loop): its observations move over."""
        if keep == drop or drop not in self.points or keep not in self.points:
            return
        target = self.points[keep]
        gone = self.points[drop]
        for k, idx in list(gone.observations.items()):
            kf = self.keyframes[k]
            kf.point_ids[idx] = -1
            if k not in target.observations:
                kf.point_ids[idx] = keep
                target.observations[k] = idx
        gone.observations = {}
        self.remove_point(drop)
        for key, value in list(self._ekf_points.items()):
            if value == drop:
                self._ekf_points[key] = keep

    def merge_segment(self, moving: int, into: int, S_into_moving: Sim3) -> list[int]:
        """Segment ``moving`` joins segment ``into`` (a re-anchoring): its keyframes'
        poses and its points are taken into ``into``'s frame by the Sim(3)
        ``S_into_moving`` (p_into = s R p_moving + t; points' stds scale by s) and its
        keyframes take ``into``'s segment id. A point moves when the keyframe that first
        observed it was in ``moving``. Returns the moved keyframe ids."""
        moved = sorted(k for k, kf in self.keyframes.items() if kf.segment == moving)
        moved_set = set(moved)
        for point in self.points.values():
            if min(point.observations, default=-1) in moved_set:
                point.p_w = S_into_moving.apply(point.p_w)
                point.sigma *= S_into_moving.s
        for k in moved:
            kf = self.keyframes[k]
            kf.set_pose(S_into_moving.compose(kf.S_w_c))
            kf.segment = into
        self._ekf_points = {((into if seg == moving else seg), fid): pid
                            for (seg, fid), pid in self._ekf_points.items()}
        return moved

    # ------------------------------------------------------------------ restore
    def restore(self, keyframes: list[MapKeyframe], points: list[MapPoint],
                vocabulary: Vocabulary | None, protected: set[int]) -> None:
        """Replace the content (a loaded map file): keyframes, points, the vocabulary and
        the ids of the keyframes in loop constraints."""
        self.keyframes = {kf.kf_id: kf for kf in keyframes}
        self.points = {p.point_id: p for p in points}
        self.vocabulary = vocabulary
        self.protected = set(protected)
        self._ekf_points = {}
        self._next_kf = 1 + max(self.keyframes, default=-1)
        self._next_point = 1 + max(self.points, default=-1)
        self._trained_at = len(self.keyframes)
