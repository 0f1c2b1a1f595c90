# The multi-view start (on by default; filters/multiview_start.py, "Starting a map" in
# filters/README.md) with twice the module's parallax margin before a start is accepted.
#   monoslam run DATASET --config tools/configs/multiview_start.yaml
# At the module's margin (9 angular noise stds of a track) a short baseline's rotation /
# translation ambiguity can bias every depth by more than the first-order covariance holds
# (tests/test_multiview_start_synth.py); at 18 (ORB-SLAM's 1 deg at f = 250 px) fewer
# sequences start at all and fall back to the single-frame start (pure rotation).
frontend:
  multiview_start:
    enabled: true
    two_view:
      min_parallax_sigmas: 18.0
