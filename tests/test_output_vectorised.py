"""The front end's per-frame output (``Frontend._estimate``) against the straightforward
per-feature form it replaces (kept here as the reference): the same reports, field for
field and bit for bit, on a rendered sequence whose map fills and changes (features added,
converted and removed while the frames run)."""

from __future__ import annotations

import numpy as np
from monoslam.filters.estimate import Estimate, FeatureReport
from monoslam.filters.frame import FrameFeatures
from monoslam.filters.frontend import Frontend
from monoslam.filters.map_points import map_points
from monoslam.tools.config import load_config
from monoslam.tools.io.synth import SynthOptions

from tests.renders import rendered


def reference_reports(frontend: Frontend, frame: FrameFeatures | None) -> list[FeatureReport]:
    """One report per feature of the state, by a Python loop over the slots with a copy
    of each per-row value."""
    state = frontend.state
    assert state is not None
    rows = frame.row_of() if frame is not None else {}
    points, covs_w, kinds = map_points(state)
    reports = []
    for slot, p_w, cov, kind in zip(state.slots(), points, covs_w, kinds):
        r = rows.get(slot.feature_id)
        if r is not None and frame is not None and frame.pred.visible[r]:
            res = frame.search
            reports.append(FeatureReport(
                slot.feature_id, p_w, cov, kind,
                uv_predicted=frame.pred.uv_px[r].copy(), S=frame.S[r].copy(),
                uv_measured=res.uv_px[r].copy() if res.found[r] else None,
                matched=bool(frame.accepted[r]), searched=bool(res.searched[r]),
            ))
        else:
            reports.append(FeatureReport(slot.feature_id, p_w, cov, kind))
    return reports


def _same(a: object, b: object) -> bool:
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        return (isinstance(a, np.ndarray) and isinstance(b, np.ndarray)
                and a.shape == b.shape and a.dtype == b.dtype and np.array_equal(a, b))
    return type(a) is type(b) and a == b


def test_reports_equal_the_per_feature_loop(monkeypatch) -> None:
    seed = 1
    data = rendered(SynthOptions(width=320, height=240, frames=40, motion="fast",
                                 seed=seed)).data
    frontend = Frontend(data.camera, load_config(None).frontend, seed=seed)
    checked = {"frames": 0, "matched": 0, "unseen": 0}
    original = Frontend._estimate

    def checking(self: Frontend, timestamp_s: float, frame_index: int,
                 frame: FrameFeatures | None, *args: object) -> Estimate:
        estimate = original(self, timestamp_s, frame_index, frame, *args)
        if self.state is None:
            return estimate
        ref = reference_reports(self, frame)
        assert len(estimate.features) == len(ref)
        for got, want in zip(estimate.features, ref, strict=True):
            for name in FeatureReport.__dataclass_fields__:
                assert _same(getattr(got, name), getattr(want, name)), name
            checked["matched"] += got.matched
            checked["unseen"] += got.uv_predicted is None
        # the reports own their rows: writing into one changes no other, nor the frame
        if frame is not None and estimate.features and estimate.features[0].S is not None:
            before = frame.S.copy()
            estimate.features[0].S[...] = -1.0
            assert np.array_equal(frame.S, before)
        checked["frames"] += 1
        return estimate

    monkeypatch.setattr(Frontend, "_estimate", checking)
    for f in data.frames:
        frontend.process(f.gray, f.timestamp_s, f.index)
    assert checked["frames"] >= 35 and checked["matched"] > 0
