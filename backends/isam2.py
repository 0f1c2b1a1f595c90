"""Incremental smoothing with iSAM2 (Kaess et al. 2012): one ``update`` per keyframe.

The loop of GTSAM's examples: each keyframe's new factors and new values go to
``ISAM2.update`` and are then forgotten here; iSAM2 keeps the linearisation point and
relinearises variables whose delta exceeds ``isam2_relinearize_threshold``.
``optimise()`` runs ``isam2_extra_updates`` empty updates (more Gauss-Newton steps on the
affected cliques) and refreshes the estimate.
"""

from __future__ import annotations

import gtsam
import numpy as np
from monoslam.filters.camera import CameraModel

from .common import GraphBackendBase
from .config import BackendConfig
from .graph import keyframe_poses, landmark_keys
from .keyframes import Keyframe


class Isam2Backend(GraphBackendBase):
    name = "isam2"

    def __init__(self, camera: CameraModel, config: BackendConfig) -> None:
        super().__init__(camera, config)
        params = gtsam.ISAM2Params()
        params.setRelinearizeThreshold(config.isam2_relinearize_threshold)
        params.relinearizeSkip = config.isam2_relinearize_skip
        self.isam = gtsam.ISAM2(params)
        self._estimate = gtsam.Values()

    def add_keyframe(self, kf: Keyframe) -> None:
        with self._timed(self._update_ms):
            inc = self.builder.add(kf)
            self._call_gtsam(f"update at keyframe {kf.keyframe_id}",
                             lambda: self.isam.update(inc.graph, inc.values))
            self._estimate = self.isam.calculateEstimate()

    def add_keyframes(self, kfs: list[Keyframe]) -> None:
        """Several keyframes in one iSAM2 update (a worker catching up merges its backlog
        this way: one relinearisation and re-elimination instead of one per keyframe)."""
        if len(kfs) == 1:
            self.add_keyframe(kfs[0])
            return
        with self._timed(self._update_ms):
            graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
            for kf in kfs:
                inc = self.builder.add(kf)
                graph.push_back(inc.graph)
                values.insert(inc.values)
            self._call_gtsam(f"update at keyframes {kfs[0].keyframe_id}..{kfs[-1].keyframe_id}",
                             lambda: self.isam.update(graph, values))
            self._estimate = self.isam.calculateEstimate()

    def optimise(self) -> None:
        self.check_optimisable()
        with self._timed(self._optimise_ms):
            for _ in range(self.config.isam2_extra_updates):
                self._call_gtsam("extra update", lambda: self.isam.update())
            self._estimate = self._call_gtsam("estimate", self.isam.calculateEstimate)

    def keyframe_poses(self) -> dict[int, np.ndarray]:
        return keyframe_poses(self._estimate, self.builder.keyframes)

    def landmarks(self) -> dict[int, np.ndarray]:
        return landmark_keys(self._estimate, self.builder.active)
