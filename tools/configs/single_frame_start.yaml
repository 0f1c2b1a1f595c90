# The single-frame start for targetless starts (filters/README.md, "Starting a map"): the
# EKF starts on the first frame with features of unknown depth at the depth prior, and the
# scale settles as they converge. The default is the multi-view start
# (frontend.multiview_start): `monoslam bench report` measures this against it on the same
# sequences and seeds (tools/docs/RESULTS.md, "with the single-frame start").
#   monoslam run DATASET --config tools/configs/single_frame_start.yaml
frontend:
  multiview_start:
    enabled: false
