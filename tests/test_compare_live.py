"""``monoslam compare``'s causal methods: ``live_optimised`` (the keyframe map's optimised
pose stream) and ``live_isam2`` (each keyframe's iSAM2 pose right after its update)."""

from __future__ import annotations

import dataclasses

import numpy as np
from monoslam.backends.mapping.relocaliser import KeyframeRelocaliser
from monoslam.backends.smoother.config import BackendConfig
from monoslam.filters.config import FrontendConfig
from monoslam.tools.compare import causal_isam2_updates, compare_run
from monoslam.tools.io.synth import SynthOptions
from monoslam.tools.offline import finish_keyframe_map, run_frontend, summarise

from tests.mapworld import inline_config
from tests.renders import rendered


def test_the_causal_methods_are_scored_beside_the_others() -> None:
    seq = rendered(SynthOptions(width=320, height=240, frames=50, motion="smooth",
                                seed=3)).data
    base = inline_config()
    config = dataclasses.replace(
        base, orb=dataclasses.replace(base.orb, features=300),
        local_ba=dataclasses.replace(base.local_ba, enabled=True, iterations=3,
                                     max_points=300))
    reloc = KeyframeRelocaliser(seq.camera, config, lossless=True)
    run = run_frontend(seq, FrontendConfig(), progress=False, relocaliser=reloc)
    finish_keyframe_map(run, reloc)
    assert run.map_updates
    result = compare_run(run, seq.groundtruth, BackendConfig(),
                         ("ekf", "isam2", "live_isam2", "live_optimised"))
    for method in ("ekf", "isam2", "live_isam2", "live_optimised"):
        assert result[method]["ate_rmse_m"] is not None, method
    summary = summarise(run, seq.groundtruth)
    # the run's summary scores the same causal stream as compare's live_optimised
    assert summary["ate_live_optimised_rmse_m"] == result["live_optimised"]["ate_rmse_m"]
    started = [e for e in run.estimates if e.n_features_in_state > 0]
    updates, ms = causal_isam2_updates(started, seq.camera, BackendConfig())
    assert updates and len(ms) >= len(updates)
    stamps = {e.frame_index: e.timestamp for e in started}
    for u in updates:  # each from its own keyframe, usable from that frame on
        assert u.basis_frame == u.frame_index and u.timestamp_s == stamps[u.frame_index]
        assert u.source == "isam2" and np.isfinite(u.correction.to_array()).all()
