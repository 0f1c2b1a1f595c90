"""Records (``records.py``) as Rerun entities. One :class:`RerunLogger` per recording;
``rerun`` is imported only when a logger is made (``monoslam[viewer]``).

Entity tree (``<cam>`` is the camera name; every camera's filter has its own world):

=====================================  ======================================================
``world``                              view coordinates: x right, y down, z forward (the
                                       filter's world is its first camera)
``world/<cam>/camera``                 Transform3D per processed frame (T_w_c)
``world/<cam>/camera/image``           Pinhole from the calibration (the frustum); the image
                                       (offline: the frame; live: the ``annotated`` JPEG)
``world/<cam>/camera/image/features``  offline: 3-sigma innovation ellipses of the searched
                                       features, predicted and measured pixels (green
                                       matched, red missed or rejected, blue not searched)
``world/<cam>/trajectory``             the EKF path so far (LineStrips3D)
``world/<cam>/position_cov``           3-sigma ellipsoid of the camera position
``world/<cam>/map/{xyz,inverse_depth}``  feature positions (points) ...
``.../{xyz,inverse_depth}/cov``        ... and their 3-sigma ellipsoids
``world/<cam>/backend/keyframes``      the backend's optimised keyframes (and path)
``world/<cam>/backend/ekf_keyframes``  the EKF's poses of the same frames
``world/<cam>/backend/landmarks``      optimised landmarks
``world/<cam>/backend/loop_closures``  segments between loop-closed keyframes (when sent)
``world/<cam>/events/*``               new maps, multi-view starts, relocalisations (markers)
``world/<cam>/groundtruth``            offline: ground truth mapped into the filter's world
``plots/<cam>/...``                    latency_ms/*, features/{in_state,measured}, nis,
                                       tracking (2 tracking, 1 initialising, 0 lost),
                                       rates/*, dropped, error_m (offline)
``log/<cam>``                          text events (state changes, backend errors)
=====================================  ======================================================

Timelines: ``frame`` (the frame's sequence number) and ``stamp`` (capture time, s).
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from typing import Any

import numpy as np
from monoslam.filters.camera import CameraModel

from .records import (
    N_SIGMA,
    TRACKING_LEVELS,
    BackendRecord,
    MapRecord,
    OverlayRecord,
    PoseRecord,
    ellipse_polylines,
    ellipsoids,
)

STATUS_RGB = {
    "matched": (0, 200, 0),
    "rejected": (255, 0, 0),
    "missed": (255, 0, 0),
    "not_searched": (0, 96, 255),
    "not_predicted": (160, 160, 160),
}
EKF_RGB = (40, 150, 255)
BACKEND_RGB = (255, 140, 0)
GROUNDTRUTH_RGB = (230, 230, 230)
EPOCH_LIKE_S = 1e8  # stamps above this (1973) are taken for Unix time
MAX_PATH_POINTS = 2000  # a long live path is thinned to this many points when re-logged


def import_rerun() -> Any:
    """``rerun``, or a RuntimeError saying how to install it."""
    try:
        import rerun
    except ImportError as exc:
        raise RuntimeError(
            "rerun-sdk is not installed: pip install 'monoslam[viewer]'") from exc
    return rerun


def _colours(status: np.ndarray) -> np.ndarray:
    return np.array([STATUS_RGB.get(str(s), STATUS_RGB["not_predicted"]) for s in status],
                    dtype=np.uint8).reshape(-1, 3)


def blueprint(cameras: Iterable[str]) -> Any:
    """The default layout: 3D world left; per camera its image; time plots below."""
    import rerun.blueprint as rrb

    cams = list(cameras)
    images = [rrb.Spatial2DView(origin=f"world/{c}/camera/image", name=f"{c} image")
              for c in cams]
    plots = []
    for c in cams:
        plots.append(rrb.Horizontal(
            rrb.Tabs(
                rrb.TimeSeriesView(origin=f"plots/{c}/features", name=f"{c} features"),
                rrb.TimeSeriesView(origin=f"plots/{c}/tracking", name=f"{c} tracking"),
                rrb.TimeSeriesView(origin=f"plots/{c}/rates", name=f"{c} rates"),
            ),
            rrb.Tabs(
                rrb.TimeSeriesView(origin=f"plots/{c}/latency_ms", name=f"{c} latency ms"),
                rrb.TimeSeriesView(origin=f"plots/{c}/nis", name=f"{c} NIS"),
                rrb.TimeSeriesView(origin=f"plots/{c}/error_m", name=f"{c} error m"),
                rrb.TextLogView(origin=f"log/{c}", name=f"{c} log"),
            ),
        ))
    right = rrb.Vertical(*images, *plots) if cams else rrb.TextLogView(origin="log")
    return rrb.Blueprint(
        rrb.Horizontal(rrb.Spatial3DView(origin="world", name="world"), right,
                       column_shares=[3, 2]),
        rrb.BlueprintPanel(state="collapsed"),
        rrb.SelectionPanel(state="collapsed"),
        rrb.TimePanel(state="collapsed", timeline="frame"),
    )


class RerunLogger:
    """Logs records of one or more cameras to one ``rerun.RecordingStream``.

    Args:
        recording: the stream (with its sinks already set: file, viewer, gRPC server).
        trajectory_every: the EKF path is re-logged every this many frames (the current
            camera every frame).
        send_blueprint: send :func:`blueprint` when a camera first appears.
    """

    def __init__(self, recording: Any, trajectory_every: int = 5,
                 send_blueprint: bool = True) -> None:
        self.rr = import_rerun()
        self.rec = recording
        self.trajectory_every = max(1, int(trajectory_every))
        self._send_blueprint = send_blueprint
        self._cameras: list[str] = []
        self._path: dict[str, list[np.ndarray]] = {}
        self._pose_by_frame: dict[str, dict[int, np.ndarray]] = {}
        self._last_state: dict[str, str] = {}
        self._events: dict[str, dict[str, list[np.ndarray]]] = {}
        self._frames_logged: dict[str, int] = {}
        self._calibrated: set[str] = set()
        self._stamp_type: str | None = None
        self.rec.log("world", self.rr.ViewCoordinates.RDF, static=True)

    # time -----------------------------------------------------------------------------
    def _time(self, frame: int | None, stamp_s: float | None) -> None:
        if frame is not None:
            self.rec.set_time("frame", sequence=int(frame))
        if stamp_s is not None and np.isfinite(stamp_s):
            self.rec.set_time("stamp", **{self._stamp_kind(stamp_s): float(stamp_s)})

    def _stamp_kind(self, stamp_s: float) -> str:
        """``timestamp`` (shown as a date) when the first stamp looks like Unix time (TUM
        datasets, device clocks), else ``duration`` (seconds from the sequence start)."""
        if self._stamp_type is None:
            self._stamp_type = "timestamp" if stamp_s > EPOCH_LIKE_S else "duration"
        return self._stamp_type

    def _ensure(self, camera: str) -> None:
        if camera in self._cameras:
            return
        self._cameras.append(camera)
        self._path[camera] = []
        self._pose_by_frame[camera] = {}
        self._events[camera] = {}
        self._frames_logged[camera] = 0
        rr = self.rr
        for name, colour in (("total", (255, 120, 0)), ("frontend", (40, 150, 255)),
                             ("end_to_end", (200, 60, 200))):
            self.rec.log(f"plots/{camera}/latency_ms/{name}",
                         rr.SeriesLines(colors=[colour], names=[name]), static=True)
        self.rec.log(f"plots/{camera}/features/in_state",
                     rr.SeriesLines(colors=[(40, 150, 255)], names=["in state"]), static=True)
        self.rec.log(f"plots/{camera}/features/measured",
                     rr.SeriesLines(colors=[(0, 200, 0)], names=["measured"]), static=True)
        self.rec.log(f"plots/{camera}/nis", rr.SeriesLines(
            colors=[(255, 60, 60)], names=["NIS per inlier (chi2(2) mean 2)"]), static=True)
        self.rec.log(f"plots/{camera}/tracking", rr.SeriesLines(
            colors=[(0, 200, 0)], names=["2 tracking / 1 initialising / 0 lost"]),
            static=True)
        if self._send_blueprint:
            self.rec.send_blueprint(blueprint(self._cameras), make_active=True,
                                    make_default=True)

    @property
    def cameras(self) -> list[str]:
        return list(self._cameras)

    # calibration, image ---------------------------------------------------------------
    def calibration(self, camera: str, model: CameraModel) -> None:
        """The pinhole (frustum, image plane) under the camera; static."""
        self._ensure(camera)
        self.rec.log(f"world/{camera}/camera/image", self.rr.Pinhole(
            image_from_camera=model.K, resolution=[model.width, model.height],
            camera_xyz=self.rr.ViewCoordinates.RDF, image_plane_distance=0.25,
            color=EKF_RGB), static=True)
        self._calibrated.add(camera)

    def has_calibration(self, camera: str) -> bool:
        return camera in self._calibrated

    def image_jpeg(self, camera: str, jpeg: bytes, frame: int | None = None,
                   stamp_s: float | None = None) -> None:
        self._ensure(camera)
        self._time(frame, stamp_s)
        self.rec.log(f"world/{camera}/camera/image",
                     self.rr.EncodedImage(contents=jpeg, media_type="image/jpeg"))

    def overlay(self, camera: str, frame: int, stamp_s: float, o: OverlayRecord) -> None:
        """Image-plane features: 3-sigma innovation ellipses, predicted (small) and
        measured (larger) pixels, coloured by outcome, labelled with ids."""
        self._ensure(camera)
        self._time(frame, stamp_s)
        rr = self.rr
        base = f"world/{camera}/camera/image/features"
        colours = _colours(o.status)
        # As in ``monoslam run --video``: no ellipse for a feature that was not searched
        # (its gate was too large, or over the per-frame budget).
        has_S = np.all(np.isfinite(o.S), axis=(1, 2)) & (o.status != "not_searched")
        strips = ellipse_polylines(o.uv_predicted[has_S], o.S[has_S], N_SIGMA)
        self.rec.log(f"{base}/ellipses", rr.LineStrips2D(
            list(strips), colors=colours[has_S], radii=rr.Radius.ui_points(1.0)))
        self.rec.log(f"{base}/predicted", rr.Points2D(
            o.uv_predicted, colors=colours, radii=rr.Radius.ui_points(2.0),
            labels=[str(i) for i in o.ids], show_labels=False))
        measured = np.all(np.isfinite(o.uv_measured), axis=1)
        self.rec.log(f"{base}/measured", rr.Points2D(
            o.uv_measured[measured], colors=colours[measured],
            radii=rr.Radius.ui_points(3.5)))

    # pose -----------------------------------------------------------------------------
    def pose(self, camera: str, p: PoseRecord) -> None:
        """Camera transform, its position ellipsoid, the path, plots and events."""
        self._ensure(camera)
        self._time(p.frame, p.stamp_s)
        rr = self.rr
        plots = f"plots/{camera}"
        for name, value in p.latency_ms.items():
            if value is not None and np.isfinite(value):
                self.rec.log(f"{plots}/latency_ms/{name}", rr.Scalars(float(value)))
        self.rec.log(f"{plots}/features/in_state", rr.Scalars(float(p.n_features)))
        self.rec.log(f"{plots}/features/measured", rr.Scalars(float(p.n_matched)))
        if p.nis is not None and np.isfinite(p.nis):
            self.rec.log(f"{plots}/nis", rr.Scalars(float(p.nis)))
        self.rec.log(f"{plots}/tracking", rr.Scalars(TRACKING_LEVELS.get(p.state, -1.0)))
        if self._last_state.get(camera) != p.state:
            self.rec.log(f"log/{camera}", rr.TextLog(
                f"frame {p.frame}: {p.state}", level="WARN" if p.state == "lost" else "INFO"))
            self._last_state[camera] = p.state
        if not p.finite:
            self.rec.log(f"log/{camera}", rr.TextLog(f"frame {p.frame}: non-finite pose",
                                                     level="ERROR"))
            return
        q = np.asarray(p.q_wc_wxyz, dtype=np.float64)
        self.rec.log(f"world/{camera}/camera", rr.Transform3D(
            translation=p.position_w, quaternion=rr.Quaternion(xyzw=q[[1, 2, 3, 0]])))
        if p.cov_position_w is not None:
            half, q_xyzw = ellipsoids(p.cov_position_w[None])
            self.rec.log(f"world/{camera}/position_cov", rr.Ellipsoids3D(
                centers=[p.position_w], half_sizes=half, quaternions=q_xyzw,
                colors=[EKF_RGB]))
        if p.multiview_start:  # the provisional map replaced: a start, not a loss
            self._event(camera, "multiview_start", p, (0, 200, 255))
        elif p.reinitialised and self._frames_logged[camera] > 0:  # not the first start
            self._event(camera, "reinitialised", p, (255, 0, 255))
        if p.relocalised:
            self._event(camera, "relocalised", p, (255, 220, 0))
        path = self._path[camera]
        path.append(np.asarray(p.position_w, dtype=np.float64))
        self._pose_by_frame[camera][int(p.frame)] = np.asarray(p.position_w, dtype=np.float64)
        self._frames_logged[camera] += 1
        if self._frames_logged[camera] % self.trajectory_every == 1 or self.trajectory_every == 1:
            self._log_path(camera)

    def _event(self, camera: str, kind: str, p: PoseRecord, colour: tuple[int, int, int]
               ) -> None:
        marks = self._events[camera].setdefault(kind, [])
        marks.append(np.asarray(p.position_w, dtype=np.float64))
        self.rec.log(f"world/{camera}/events/{kind}", self.rr.Points3D(
            np.array(marks), colors=[colour], radii=self.rr.Radius.ui_points(6.0)))
        self.rec.log(f"log/{camera}", self.rr.TextLog(f"frame {p.frame}: {kind}",
                                                      level="WARN"))

    def _log_path(self, camera: str) -> None:
        path = self._path[camera]
        if len(path) < 2:
            return
        pts = np.array(path)
        if len(pts) > MAX_PATH_POINTS:
            keep = np.unique(np.linspace(0, len(pts) - 1, MAX_PATH_POINTS).astype(int))
            pts = pts[keep]
        self.rec.log(f"world/{camera}/trajectory", self.rr.LineStrips3D(
            [pts], colors=[EKF_RGB], radii=self.rr.Radius.ui_points(1.5)))

    def flush_paths(self) -> None:
        """Re-log every camera's full path (at the end of a run)."""
        for camera in self._cameras:
            self._log_path(camera)

    # map ------------------------------------------------------------------------------
    def map(self, camera: str, m: MapRecord) -> None:
        """Feature points by kind, coloured by outcome, with 3-sigma ellipsoids."""
        self._ensure(camera)
        self._time(m.frame, m.stamp_s)
        rr = self.rr
        finite = np.all(np.isfinite(m.p_w), axis=1)
        clip_m = self._clip_m(camera, m.p_w[finite])
        for kind, mask in (("xyz", ~m.inverse_depth), ("inverse_depth", m.inverse_depth)):
            sel = mask & finite
            base = f"world/{camera}/map/{kind}"
            colours = _colours(m.status[sel])
            self.rec.log(base, rr.Points3D(
                m.p_w[sel], colors=colours, labels=[str(i) for i in m.ids[sel]],
                show_labels=False,
                radii=rr.Radius.ui_points(4.0 if kind == "xyz" else 2.5)))
            half, q_xyzw = ellipsoids(m.cov_p_w[sel])
            self.rec.log(f"{base}/cov", rr.Ellipsoids3D(
                centers=m.p_w[sel], half_sizes=np.minimum(half, clip_m), quaternions=q_xyzw,
                colors=colours, line_radii=rr.Radius.ui_points(0.5)))

    def _clip_m(self, camera: str, p_w: np.ndarray) -> float:
        """Largest drawn half-axis: half the median distance of the map from the camera. A
        low-parallax inverse-depth feature's first-order 3-sigma ellipsoid reaches far
        along its ray and would set the zoom of the 3D view; drawing it clipped at the
        scene's scale keeps the map readable (the direction is kept)."""
        path = self._path.get(camera)
        origin = path[-1] if path else np.zeros(3)
        if not len(p_w):
            return float("inf")
        return float(max(0.5 * np.median(np.linalg.norm(p_w - origin, axis=1)), 1e-6))

    # backend --------------------------------------------------------------------------
    def backend(self, camera: str, b: BackendRecord, frame: int | None = None) -> None:
        """Optimised keyframes and landmarks beside the EKF's poses of the same frames;
        loop-closure segments when the snapshot has them."""
        self._ensure(camera)
        rr = self.rr
        last = int(b.frame_indices[-1]) if len(b.frame_indices) else frame
        self._time(frame if frame is not None else last,
                   float(b.stamps_s[-1]) if len(b.stamps_s) else None)
        base = f"world/{camera}/backend"
        p_kf = np.asarray(b.T_w_c, dtype=np.float64).reshape(-1, 4, 4)[:, :3, 3]
        self.rec.log(f"{base}/keyframes", rr.Points3D(
            p_kf, colors=[BACKEND_RGB], radii=rr.Radius.ui_points(4.0),
            labels=[str(int(i)) for i in b.frame_indices], show_labels=False))
        if len(p_kf) >= 2:
            self.rec.log(f"{base}/path", rr.LineStrips3D(
                [p_kf], colors=[BACKEND_RGB], radii=rr.Radius.ui_points(1.5)))
        ekf = self._pose_by_frame.get(camera, {})
        pairs = [(ekf[int(i)], p) for i, p in zip(b.frame_indices, p_kf) if int(i) in ekf]
        if pairs:
            self.rec.log(f"{base}/ekf_keyframes", rr.Points3D(
                np.array([a for a, _ in pairs]), colors=[EKF_RGB],
                radii=rr.Radius.ui_points(4.0)))
            self.rec.log(f"{base}/ekf_to_backend", rr.LineStrips3D(
                [np.array(pair) for pair in pairs], colors=[(200, 200, 200)],
                radii=rr.Radius.ui_points(0.5)))
        if len(b.landmarks_p_w):
            self.rec.log(f"{base}/landmarks", rr.Points3D(
                b.landmarks_p_w, colors=[BACKEND_RGB], radii=rr.Radius.ui_points(2.0)))
        if len(b.loop_closures):
            index = {int(i): p for i, p in zip(b.frame_indices, p_kf)}
            segs = [np.array([index[int(a)], index[int(c)]]) for a, c in b.loop_closures
                    if int(a) in index and int(c) in index]
            if segs:
                self.rec.log(f"{base}/loop_closures", rr.LineStrips3D(
                    segs, colors=[(255, 220, 0)], radii=rr.Radius.ui_points(3.0)))

    # status, text, offline extras -----------------------------------------------------
    def scalars(self, camera: str, group: str, values: Mapping[str, float | None],
                frame: int | None = None, stamp_s: float | None = None) -> None:
        """``plots/<cam>/<group>/<name>`` scalars (status rates, drop counts...)."""
        self._ensure(camera)
        self._time(frame, stamp_s)
        for name, value in values.items():
            if value is not None and np.isfinite(value):
                self.rec.log(f"plots/{camera}/{group}/{name}", self.rr.Scalars(float(value)))

    def text(self, camera: str, text: str, level: str = "INFO") -> None:
        self._ensure(camera)
        self.rec.log(f"log/{camera}", self.rr.TextLog(text, level=level))

    def path(self, camera: str, name: str, positions: np.ndarray,
             colour: tuple[int, int, int] = GROUNDTRUTH_RGB) -> None:
        """A static reference path ``world/<cam>/<name>`` (ground truth, a method)."""
        self._ensure(camera)
        pts = np.asarray(positions, dtype=np.float64).reshape(-1, 3)
        pts = pts[np.all(np.isfinite(pts), axis=1)]
        self.rec.log(f"world/{camera}/{name}", self.rr.LineStrips3D(
            [pts], colors=[colour], radii=self.rr.Radius.ui_points(1.5)), static=True)

    def series(self, camera: str, name: str, frames: np.ndarray, stamps_s: np.ndarray,
               values: np.ndarray) -> None:
        """A whole time series at once (``plots/<cam>/<name>``), e.g. per-frame error."""
        self._ensure(camera)
        if not len(values):
            return
        rr = self.rr
        self.rec.send_columns(
            f"plots/{camera}/{name}",
            indexes=[rr.TimeColumn("frame", sequence=np.asarray(frames, dtype=np.int64)),
                     rr.TimeColumn("stamp", **{self._stamp_kind(float(stamps_s[0])):
                                               np.asarray(stamps_s, dtype=np.float64)})],
            columns=rr.Scalars.columns(scalars=np.asarray(values, dtype=np.float64)),
        )
