# The multi-view start for targetless starts (filters/multiview_start.py, "Starting a map"
# in filters/README.md): corners are tracked from the first frame until the parallax
# suffices, reconstructed from three or more views and bundle-adjusted, and the EKF starts
# from that reconstruction (pose, velocity, points with their joint covariance) instead of
# from features of unknown depth at a guessed scale.
#   monoslam run DATASET --config tools/configs/multiview_start.yaml
# Off by default: `monoslam bench report` measures it against the defaults on the same
# sequences and seeds (tools/docs/RESULTS.md, "with the multi-view start").
frontend:
  multiview_start:
    enabled: true
    two_view:
      # twice the module's margin: 18 angular noise stds of a track (4.5 px of parallax
      # at the 50th point; ORB-SLAM's 1 deg at f = 250 px). At 9 a short baseline's
      # rotation / translation ambiguity can bias every depth by more than the
      # first-order covariance holds (tests/test_multiview_start_synth.py).
      min_parallax_sigmas: 18.0
