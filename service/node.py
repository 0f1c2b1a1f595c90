"""The live service node: zenoh subscriptions, publishers and queryables around one
pipeline per served camera.

A camera's pipeline runs in its own worker process (:mod:`monoslam.service.workers`,
``service.workers: process``, the default) or as threads of this process
(:class:`~monoslam.service.pipeline.CameraPipeline`, ``workers: thread``). Which cameras
this instance serves is decided with the other instances through liveliness tokens
(:mod:`monoslam.service.claims`). Every zenoh callback is guarded
(:mod:`monoslam.service.callbacks`): nothing a client sends raises inside one.

Keys are listed in :mod:`monoslam.service.keys` and README.md. The node is
``with ServiceNode(session, config, factory) as node: ...``; closing undeclares the
subscriptions first, then stops every pipeline after its current frame.
"""

from __future__ import annotations

import contextlib
import itertools
import logging
import threading
import time
from collections.abc import Mapping, Sequence
from typing import Any, Protocol

import zenoh
from monoslam.filters.camera import CameraModel

from .assembly import (
    ROS2_POSE_OPTIMISED_TOPIC,
    ROS2_POSE_TOPIC,
    OutputPlan,
    SinkFactory,
    camera_outputs,
    pipeline_settings,
)
from .calibration import calibration_from_json
from .callbacks import CallbackFailures, guarded
from .camera_io import load_camera
from .claims import CameraClaims
from .codecs import DecodeLimits
from .config import ServiceConfig
from .frames import (
    SAMPLE_MONOSLAM,
    SAMPLE_ROS2_COMPRESSED,
    SAMPLE_ROS2_IMAGE,
    FrontendFactory,
    RawSample,
    bind_camera,
)
from .keys import (
    ROS2_COMPRESSED_TYPE,
    ROS2_IMAGE_TYPE,
    ROS2_POSE_TYPE,
    camera_from_key,
    camera_key,
    ros2_key,
)
from .messages import safe_json, to_json
from .pipeline import CameraPipeline
from .ros2 import COMPRESSED_IMAGE, IMAGE, POSE_STAMPED, Ros2Codec
from .ros2_graph import GraphEntity, entity_token, graph_tokens
from .status import ThrottledLog
from .trajectory import Trajectory, format_tum
from .workers import (
    ProcessPipeline,
    WorkerJob,
    WorkerPool,
    check_picklable,
    start_process_pipeline,
)

log = logging.getLogger(__name__)

__all__ = ["QUERY_TOPICS", "ServiceNode", "SinkFactory"]

QUERY_TOPICS = ("trajectory", "map", "config", "reset")
GUARDED_TOPICS = ("config", "reset")
"""Queryables that answer only a query for their exact key: an access-control rule names
the exact keys (``monoslam/*/config`` matches ``monoslam/cam0/config``), and a wildcard
query (``monoslam/**``, ``monoslam/cam0/*``, ``monoslam/cam0/conf$*``) must not get
around it; such a query gets one error reply per guarded key instead."""
"""Topics with a queryable on ``<prefix>/*/<topic>``."""

_FLEET_TICK_S = 0.1
_STANDBY_RETRY_S = 2.0


class Pipeline(Protocol):
    """What the node needs of a camera pipeline (in-process or in a worker process)."""

    camera: str

    def submit(self, sample: RawSample) -> None: ...
    def request_reset(self) -> None: ...
    def status(self) -> dict[str, object]: ...
    def trajectory(self) -> Trajectory: ...
    def map_message(self) -> dict[str, object]: ...
    def close(self, timeout_s: float = 5.0) -> Any: ...


def _attachment_bytes(sample: zenoh.Sample) -> bytes | None:
    attachment = sample.attachment
    return attachment.to_bytes() if attachment is not None else None


def _is_exact(key_expr: zenoh.KeyExpr) -> bool:
    """A key expression without wildcards (``*``, ``**``, ``$*``)."""
    return "*" not in str(key_expr)


class TopicPublishers:
    """The zenoh publishers of one served camera, addressed by topic (pose, map, status,
    annotated, backend/trajectory, the ROS 2 pose). ``mute`` stops every put at once
    (a camera given up to another instance must not publish a single pose more)."""

    def __init__(self, session: zenoh.Session, config: ServiceConfig, camera: str,
                 plan: OutputPlan, ros2: Ros2Codec, graph_token: str | None = None) -> None:
        self._muted = False
        self._pubs: dict[str, zenoh.Publisher] = {}
        self._tokens: list[Any] = []
        self._warn = ThrottledLog(log, config.log_every_s)
        prefix = config.key_prefix

        def declare(topic: str, key: str, encoding: str, express: bool = False) -> None:
            self._pubs[topic] = session.declare_publisher(
                key, encoding=encoding, congestion_control=zenoh.CongestionControl.DROP,
                express=express)

        declare("pose", camera_key(prefix, camera, "pose"), "application/json", True)
        declare("pose_optimised", camera_key(prefix, camera, "pose_optimised"),
                "application/json", True)
        declare("status", camera_key(prefix, camera, "status"), "application/json")
        if plan.map:
            declare("map", camera_key(prefix, camera, "map"), "application/json")
        if plan.annotated:
            declare("annotated", camera_key(prefix, camera, "annotated"), "image/jpeg")
        if plan.backend:
            declare("backend/trajectory", camera_key(prefix, camera, "backend/trajectory"),
                    "application/json")
        if plan.ros2_pose:
            declare(ROS2_POSE_TOPIC,
                    ros2_key(config.ros2_domain, f"{prefix}/{camera}/pose", ROS2_POSE_TYPE,
                             ros2.type_hash(POSE_STAMPED)), "application/cdr", True)
            declare(ROS2_POSE_OPTIMISED_TOPIC,
                    ros2_key(config.ros2_domain, f"{prefix}/{camera}/pose_optimised",
                             ROS2_POSE_TYPE, ros2.type_hash(POSE_STAMPED)),
                    "application/cdr", True)
            if graph_token is not None:  # rmw_zenoh's MP token: ROS 2 tools see the topic
                self._tokens.append(session.liveliness().declare_token(graph_token))

    def put(self, topic: str, payload: bytes, attachment: bytes | None = None) -> None:
        if self._muted:
            return
        pub = self._pubs.get(topic)
        if pub is None:
            self._warn.warning(f"topic-{topic}", f"no publisher for topic {topic!r}")
            return
        try:
            if attachment is None:
                pub.put(payload)
            else:
                pub.put(payload, attachment=attachment)
        except zenoh.ZError as exc:
            self._warn.warning(f"put-{topic}", f"{topic} publish failed: {exc}")

    def mute(self) -> None:
        self._muted = True

    def close(self) -> None:
        self._muted = True
        for entity in [*self._tokens, *self._pubs.values()]:
            with contextlib.suppress(zenoh.ZError):
                entity.undeclare()
        self._pubs.clear()
        self._tokens.clear()


class ServiceNode:
    """Serves the cameras this instance owns (any camera seen on ``<prefix>/*/image``,
    or the configured ones), up to ``max_cameras``, sharing them with other instances.

    Args:
        session: an open zenoh session (the caller owns and closes it).
        config: the ``service:`` section.
        frontend_factory: builds one front end per camera calibration; with worker
            processes it must be picklable (a class or a module-level callable object).
        effective_config: the text replied on ``<prefix>/<camera>/config``.
        sink_factories: extra estimate sinks per camera (picklable with processes).
        calibrations: camera models by name; they take precedence over the config's
            calibration files and the publishers' calibration replies.
        calibration_timeout_s: how long to wait for a publisher's calibration reply.
        backend: a ``monoslam.backends.smoother.config.BackendConfig`` (None: no backend).
    """

    def __init__(
        self,
        session: zenoh.Session,
        config: ServiceConfig,
        frontend_factory: FrontendFactory,
        *,
        effective_config: str = "",
        sink_factories: Sequence[SinkFactory] = (),
        calibrations: Mapping[str, CameraModel] | None = None,
        calibration_timeout_s: float = 1.0,
        backend: Any = None,
    ) -> None:
        self._session = session
        self._config = config
        self._factory = frontend_factory
        self._effective_config = effective_config
        self._sink_factories = list(sink_factories)
        self._backend = backend
        self._plan = OutputPlan.of(config, backend)
        self._calibration_timeout_s = calibration_timeout_s
        self._limits = DecodeLimits(config.max_payload_bytes, config.max_image_pixels)
        self._ros2 = Ros2Codec(config.ros2_distro)
        self._warn = ThrottledLog(log, config.log_every_s)
        self.failures = CallbackFailures(log, config.log_every_s)
        self._lock = threading.Lock()
        self._started = threading.Condition(self._lock)  # a pipeline was added
        self._pipelines: dict[str, Pipeline] = {}
        self._outputs: dict[str, TopicPublishers] = {}
        self._declared: list[Any] = []
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._calibrations: dict[str, CameraModel] = {}
        for entry in config.cameras:
            if entry.calibration:
                self._calibrations[entry.name] = load_camera(entry.calibration)
        self._calibrations.update(calibrations or {})
        if config.workers == "process":
            check_picklable(frontend_factory, "the front-end factory")
            for factory in self._sink_factories:
                check_picklable(factory, "a sink factory")
        self._pool: WorkerPool | None = None
        self._claims: CameraClaims | None = None
        self.final_trajectories: dict[str, Trajectory] = {}
        self._graph_entity_ids = itertools.count(1)
        self.unknown_camera_samples = 0
        self._last_frame_s: dict[str, float] = {}  # a sample's arrival per camera, s
        self.idle_released = 0
        self._standby_busy: set[str] = set()  # cameras whose standby is being asked for
        self._standby_tried_s: dict[str, float] = {}
        self._queried_calibrations: dict[str, CameraModel] = {}  # for standbys
        self._standby_cameras: frozenset[str] = frozenset()  # a spare has a standby of
        self._newest_unserved: dict[str, RawSample] = {}  # their newest frame

    # ------------------------------------------------------------------ lifecycle
    def __enter__(self) -> ServiceNode:
        self.start()
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()

    @property
    def zid(self) -> str:
        return str(self._session.zid())

    def _guard(self, name: str, callback: Any) -> Any:
        return guarded(name, self.failures, callback)

    def start(self) -> None:
        """Start the worker pool, join the fleet, declare subscriptions and queryables;
        start the status and fleet timers."""
        cfg = self._config
        prefix = cfg.key_prefix
        s = self._session
        if cfg.workers == "process":
            self._pool = WorkerPool(spare=cfg.spare_workers,
                                    warmup_frames=cfg.worker_warmup_frames)
            # subscribe only once a worker can take the first camera's first frame
            if not self._pool.wait_spare(60.0):
                log.warning("the spare worker process has not started after 60 s")
        if cfg.ros2_graph:  # first: the cameras' pose tokens take the next entity ids
            self._declare_ros2_graph()
        self._claims = CameraClaims(
            s, prefix, cfg.max_cameras, self._acquire, self._release,
            configured=tuple(c.name for c in cfg.cameras), settle_s=cfg.claim_settle_s,
            seen_timeout_s=cfg.publisher_timeout_s, failures=self.failures,
            on_claim=self._on_claim)
        self._claims.start()
        for entry in cfg.cameras:
            self._claims.offer(entry.name)
        image_keys = ([camera_key(prefix, c.name, "image") for c in cfg.cameras]
                      or [camera_key(prefix, "*", "image")])
        for key in image_keys:
            self._declared.append(s.declare_subscriber(key, self._guard("image",
                                                                        self._on_image)))
        for ros_input in cfg.ros2_inputs:
            for type_name, kind in ((ROS2_IMAGE_TYPE, SAMPLE_ROS2_IMAGE),
                                    (ROS2_COMPRESSED_TYPE, SAMPLE_ROS2_COMPRESSED)):
                key = ros2_key(cfg.ros2_domain, ros_input.topic, type_name, "*")
                self._declared.append(s.declare_subscriber(key, self._guard(
                    "ros2-image", self._ros2_callback(ros_input.camera, kind))))
        self._declared.append(s.declare_subscriber(camera_key(prefix, "*", "reset"),
                                                   self._guard("reset", self._on_reset_put)))
        for topic in QUERY_TOPICS:
            self._declared.append(s.declare_queryable(
                camera_key(prefix, "*", topic), self._guard(f"query-{topic}",
                                                            self._query_handler(topic))))
        for name, target in (("status", self._status_loop), ("fleet", self._fleet_loop)):
            thread = threading.Thread(target=target, name=name, daemon=True)
            thread.start()
            self._threads.append(thread)
        log.info("instance %s serving %s on %s/*/... (ROS 2 inputs: %s; %s workers)",
                 self.zid, [c.name for c in cfg.cameras] or "any camera", prefix,
                 [r.topic for r in cfg.ros2_inputs] or "none", cfg.workers)

    def close(self) -> None:
        """Undeclare everything, then stop the pipelines and the timers. Each camera's
        trajectory is kept in :attr:`final_trajectories`."""
        self._stop.set()
        for entity in self._declared:
            with contextlib.suppress(zenoh.ZError):
                entity.undeclare()
        self._declared.clear()
        for thread in self._threads:
            thread.join(0.2)  # daemons; a status round trip in progress is not waited for
        self._threads.clear()
        with self._lock:
            cameras = list(self._pipelines)
            for outputs in self._outputs.values():
                outputs.mute()  # not one pose more once the others may take over
        if self._claims is not None:
            self._claims.close()  # the others take over at once
        # every camera at once: a stop (2 s for every process) must not add them up
        stoppers = [threading.Thread(target=self._stop_camera, args=(camera, True),
                                     name=f"stop-{camera}", daemon=True)
                    for camera in cameras]
        if self._pool is not None:
            stoppers.append(threading.Thread(target=self._pool.close, name="stop-pool",
                                             daemon=True))
        for thread in stoppers:
            thread.start()
        for thread in stoppers:
            thread.join(5.0)

    # ------------------------------------------------------------------ cameras
    @property
    def cameras(self) -> list[str]:
        with self._lock:
            return sorted(self._pipelines)

    def pipeline(self, camera: str) -> Any:
        """The camera's pipeline (CameraPipeline or ProcessPipeline), or None."""
        with self._lock:
            return self._pipelines.get(camera)

    @property
    def claims(self) -> CameraClaims | None:
        return self._claims

    def _acquire(self, camera: str) -> bool:
        """Start serving ``camera`` (called by the claims once this instance owns it)."""
        with self._lock:
            if camera in self._pipelines or self._stop.is_set():
                return camera in self._pipelines
        cfg = self._config
        outputs = TopicPublishers(self._session, cfg, camera, self._plan, self._ros2,
                                   self._pose_graph_token(camera))
        factory = bind_camera(self._factory, camera, cfg)  # e.g. the camera's map file
        try:
            pipeline: Pipeline
            if self._pool is not None:
                pipeline = start_process_pipeline(
                    camera, self._pool, outputs.put, frontend=factory, config=cfg,
                    backend=self._backend, sink_factories=self._sink_factories,
                    calibration=(self._calibrations.get(camera)
                                 or self._queried_calibrations.get(camera)),
                    calibration_provider=self._query_calibration)
            else:
                handlers, sinks = camera_outputs(
                    camera, cfg, outputs.put, backend=self._backend,
                    sink_factories=self._sink_factories, ros2_codec=self._ros2)
                pipeline = CameraPipeline(
                    camera, factory, limits=self._limits,
                    calibration=self._calibrations.get(camera),
                    calibration_provider=self._query_calibration, result_handlers=handlers,
                    sinks=sinks, ros2_codec=self._ros2, **pipeline_settings(cfg))
        except Exception:
            outputs.close()
            raise
        with self._lock:
            self._pipelines[camera] = pipeline
            self._outputs[camera] = outputs
        with self._started:
            self._started.notify_all()
        log.info("camera %s: pipeline started (%s)", camera, cfg.workers)
        return True

    def _on_claim(self, camera: str) -> None:
        """Claimed, not yet owned: a standby of the camera loads its newest map now and
        relocalises the camera's newest frame."""
        if self._pool is not None:
            with self._lock:
                newest = self._newest_unserved.pop(camera, None)
            self._pool.refresh(camera, newest, self._limits)

    def _release(self, camera: str) -> None:
        """Another instance serves ``camera`` now: mute and stop it (in the background:
        a worker process takes a moment to stop)."""
        with self._lock:
            outputs = self._outputs.get(camera)
        if outputs is not None:
            outputs.mute()
        threading.Thread(target=self._stop_camera, args=(camera, False),
                         name=f"release-{camera}", daemon=True).start()

    def _stop_camera(self, camera: str, keep_trajectory: bool) -> None:
        with self._lock:
            pipeline = self._pipelines.pop(camera, None)
            outputs = self._outputs.pop(camera, None)
        self._last_frame_s.pop(camera, None)
        if outputs is not None:
            outputs.mute()
        if pipeline is not None:
            if keep_trajectory and not isinstance(pipeline, ProcessPipeline):
                self.final_trajectories[camera] = pipeline.trajectory()
            closed = pipeline.close()
            if keep_trajectory and isinstance(closed, Trajectory):  # fetched before the stop
                self.final_trajectories[camera] = closed
        if outputs is not None:
            outputs.close()

    def _query_calibration(self, camera: str) -> CameraModel | None:
        key = camera_key(self._config.key_prefix, camera, "calibration")
        try:
            replies = self._session.get(key, timeout=self._calibration_timeout_s)
            for reply in replies:
                if reply.ok is None:
                    continue
                try:
                    return calibration_from_json(reply.ok.payload.to_bytes())
                except ValueError as exc:
                    self._warn.warning("calibration", f"camera {camera}: bad calibration "
                                       f"reply: {exc}")
        except zenoh.ZError as exc:
            self._warn.warning("calibration", f"camera {camera}: calibration query: {exc}")
        self._warn.warning("no-calibration", f"camera {camera}: no calibration configured "
                           f"and none replied on {key}")
        return None

    # ------------------------------------------------------------------ callbacks
    def _route(self, camera: str) -> Pipeline | None:
        """The pipeline for a frame of ``camera``, claiming the camera if it is free."""
        with self._lock:
            pipeline = self._pipelines.get(camera)
        if pipeline is not None:  # served cameras only: made-up names are not kept
            self._last_frame_s[camera] = time.monotonic()
        if pipeline is not None or self._stop.is_set() or self._claims is None:
            return pipeline
        if self._claims.offer(camera) or self._claims.starting(camera):
            # owned; another callback thread may be creating the pipeline right now
            with self._started:
                self._started.wait_for(lambda: camera in self._pipelines
                                       or self._stop.is_set(), timeout=2.0)
                return self._pipelines.get(camera)
        return None

    def _unknown(self, camera: str, sample: RawSample | None = None) -> None:
        """A sample of a camera this instance does not serve; the newest one of a camera
        it has a standby for is kept (:meth:`_on_claim`)."""
        self.unknown_camera_samples += 1
        if sample is not None and camera in self._standby_cameras:
            with self._lock:
                self._newest_unserved[camera] = sample

    def _on_image(self, sample: zenoh.Sample) -> None:
        received_ns = time.monotonic_ns()
        camera = camera_from_key(self._config.key_prefix, str(sample.key_expr), "image")
        if camera is None:
            return
        pipeline = self._route(camera)
        if pipeline is None:
            self._unknown(camera, RawSample(camera, SAMPLE_MONOSLAM, sample.payload.to_bytes(),
                                            _attachment_bytes(sample), received_ns)
                          if camera in self._standby_cameras else None)
            return
        pipeline.submit(RawSample(camera, SAMPLE_MONOSLAM, sample.payload.to_bytes(),
                                  _attachment_bytes(sample), received_ns))

    def _ros2_callback(self, camera: str, kind: str) -> Any:
        def on_sample(sample: zenoh.Sample) -> None:
            received_ns = time.monotonic_ns()
            pipeline = self._route(camera)
            if pipeline is None:
                self._unknown(camera)
                return
            pipeline.submit(RawSample(camera, kind, sample.payload.to_bytes(),
                                      _attachment_bytes(sample), received_ns))

        return on_sample

    def _on_reset_put(self, sample: zenoh.Sample) -> None:
        camera = camera_from_key(self._config.key_prefix, str(sample.key_expr), "reset")
        pipeline = self.pipeline(camera) if camera else None
        if pipeline is not None:
            log.info("camera %s: reset requested", camera)
            pipeline.request_reset()

    def _query_handler(self, topic: str) -> Any:
        """The callback of the ``<prefix>/*/<topic>`` queryable: one reply per served
        camera whose key the query's selector intersects (``monoslam/**`` included)."""

        def on_query(query: zenoh.Query) -> None:
            with self._lock:
                pipelines = sorted(self._pipelines.items())
            refused = topic in GUARDED_TOPICS and not _is_exact(query.key_expr)
            for camera, pipeline in pipelines:
                key = camera_key(self._config.key_prefix, camera, topic)
                if not query.key_expr.intersects(zenoh.KeyExpr(key)):
                    continue
                if refused:
                    query.reply_err(to_json({"key": key, "error": f"a {topic} query needs "
                                                                  "the exact key"}))
                    continue
                self._reply(query, topic, key, camera, pipeline)

        return on_query

    def _reply(self, query: zenoh.Query, topic: str, key: str, camera: str,
               pipeline: Pipeline) -> None:
        if topic == "trajectory":
            query.reply(key, format_tum(pipeline.trajectory()), encoding="text/plain")
        elif topic == "config":
            query.reply(key, self._effective_config, encoding="text/yaml")
        elif topic == "map":
            query.reply(key, safe_json(pipeline.map_message()), encoding="application/json")
        elif topic == "reset":  # exact keys only (GUARDED_TOPICS)
            pipeline.request_reset()
            log.info("camera %s: reset requested (query)", camera)
            query.reply(key, to_json({"camera": camera, "reset": True}),
                        encoding="application/json")

    # ------------------------------------------------------------------ ROS 2 graph
    def _declare_ros2_graph(self) -> None:
        """rmw_zenoh liveliness tokens of the service's node and its image subscriptions
        (:mod:`monoslam.service.ros2_graph`); each camera's pose publisher declares its
        own with its publishers (:meth:`_pose_graph_token`)."""
        cfg = self._config
        entities = []
        for ros_input in cfg.ros2_inputs:
            entities.append(GraphEntity("MS", ros_input.topic, ROS2_IMAGE_TYPE,
                                        self._ros2.type_hash(IMAGE)))
            entities.append(GraphEntity("MS", ros_input.topic, ROS2_COMPRESSED_TYPE,
                                        self._ros2.type_hash(COMPRESSED_IMAGE)))
        lv = self._session.liveliness()
        for key in graph_tokens(cfg.ros2_domain, self.zid, cfg.ros2_node_name, entities):
            self._declared.append(lv.declare_token(key))
        self._graph_entity_ids = itertools.count(len(entities) + 1)

    def _pose_graph_token(self, camera: str) -> str | None:
        """The ``MP`` token of ``camera``'s ROS 2 pose publisher (a new entity id)."""
        cfg = self._config
        if not (cfg.ros2_graph and cfg.publish_ros2_pose):
            return None
        entity = GraphEntity("MP", f"/{cfg.key_prefix}/{camera}/pose", ROS2_POSE_TYPE,
                             self._ros2.type_hash(POSE_STAMPED))
        return entity_token(cfg.ros2_domain, self.zid, cfg.ros2_node_name,
                            next(self._graph_entity_ids), entity)

    # ------------------------------------------------------------------ timers
    def _fleet_loop(self) -> None:
        claims = self._claims
        assert claims is not None
        while not self._stop.is_set():
            due = claims.next_due_s()
            claims.wake.wait(_FLEET_TICK_S if due is None else min(_FLEET_TICK_S, due))
            claims.wake.clear()
            if self._stop.is_set():
                return
            try:
                claims.tick()
                self._release_idle()
                self._prepare_standbys()
            except Exception as exc:  # the fleet logic must keep running
                self.failures.record("fleet-tick", exc)

    def _prepare_standbys(self) -> None:
        """Have the spare workers prepare the front ends of the cameras this instance
        would take over (``claims.takeover_candidates``; at most ``spare_workers`` of
        them, by name): :mod:`monoslam.service.standby`. The calibration query runs on a
        thread of its own (not in the fleet thread), retried every
        ``_STANDBY_RETRY_S`` until one is known."""
        pool, claims = self._pool, self._claims
        if pool is None or claims is None or self._config.spare_workers == 0:
            return
        now = time.monotonic()
        ready = pool.standbys
        self._standby_cameras = frozenset(ready)
        for camera in claims.takeover_candidates()[:self._config.spare_workers]:
            if (camera in ready or camera in self._standby_busy
                    or now - self._standby_tried_s.get(camera, -1e9) < _STANDBY_RETRY_S):
                continue
            self._standby_busy.add(camera)
            self._standby_tried_s[camera] = now
            threading.Thread(target=self._prepare_standby, args=(camera, pool),
                             name=f"standby-{camera}", daemon=True).start()

    def _prepare_standby(self, camera: str, pool: WorkerPool) -> None:
        try:
            model = self._camera_model(camera)
            if model is None:
                return
            cfg = self._config
            job = WorkerJob(camera, bind_camera(self._factory, camera, cfg), cfg,
                            self._backend, tuple(self._sink_factories), model.to_mapping())
            if pool.prepare(camera, job):
                self._standby_tried_s.pop(camera, None)  # done: the next tick sees it
        except Exception as exc:  # an optimisation: never fatal
            self._warn.warning("standby", f"camera {camera}: no standby: "
                               f"{type(exc).__name__}: {exc}")
        finally:
            self._standby_busy.discard(camera)

    def _camera_model(self, camera: str) -> CameraModel | None:
        """The calibration of ``camera`` known before serving it: configured, or
        replied by its publisher (asked once, for a standby, and kept)."""
        model = self._calibrations.get(camera) or self._queried_calibrations.get(camera)
        if model is None:
            model = self._query_calibration(camera)
            if model is not None:
                self._queried_calibrations[camera] = model
        return model

    def _release_idle(self) -> None:
        """Give up the cameras (not configured ones) that sent no frame for
        ``service.camera_idle_s``: a camera slot is not held by a name that went quiet
        (a publisher gone, or someone who made up camera names to fill ``max_cameras``).
        Its trajectory is kept for the stop; a frame later claims it again."""
        idle_s = self._config.camera_idle_s
        if idle_s <= 0 or self._claims is None:
            return
        configured = {c.name for c in self._config.cameras}
        now = time.monotonic()
        with self._lock:
            served = [c for c in self._pipelines if c not in configured]
        for camera in served:
            last = self._last_frame_s.setdefault(camera, now)
            if now - last <= idle_s:
                continue
            log.warning("camera %s: no frame for %.1f s (service.camera_idle_s); released",
                        camera, now - last)
            self.idle_released += 1
            self._last_frame_s.pop(camera, None)
            self._claims.release(camera, forget=True)
            with self._lock:
                outputs = self._outputs.get(camera)
            if outputs is not None:
                outputs.mute()
            threading.Thread(target=self._stop_camera, args=(camera, True),
                             name=f"idle-{camera}", daemon=True).start()

    def _status_loop(self) -> None:
        while not self._stop.wait(self._config.status_period_s):
            self.publish_status()

    def publish_status(self) -> None:
        """Publish one status message per served camera now."""
        with self._lock:
            items = [(p, self._outputs.get(c)) for c, p in self._pipelines.items()]
        for pipeline, outputs in items:
            if outputs is None:
                continue
            try:
                message = pipeline.status()
                message["instance"] = self.zid
                outputs.put("status", safe_json(message))
            except Exception as exc:
                self._warn.warning("status", f"status failed: {type(exc).__name__}: {exc}")
