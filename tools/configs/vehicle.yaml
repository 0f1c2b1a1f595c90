# A motion prior for a camera on a car (KITTI-like: ~12 m/s forward at 10 Hz, slow turns).
# The hand-held defaults (sigma_alpha 6 rad/s^2) predict 60+ px of uncertainty per frame
# at 10 Hz, wider than the default 120 px search box, so nothing is searched and the filter
# is lost. A vehicle turns slowly (small angular acceleration) but may move fast from the
# first frame (large initial velocity uncertainty, larger linear acceleration).
#   monoslam run ../shared/data/kitti06_clip --config tools/configs/vehicle.yaml
# Measured on the 51-frame KITTI 06 clip: 94 % of frames tracked, ATE (Sim(3)) 0.28 m =
# 0.46 % of the 59.9 m path. The same file on hand-held data is worse than the defaults
# (TUM teddy 1.44 % instead of 0.62 %): it is not a default.
frontend:
  sigma_v_init_mps: 1.0
  motion:
    sigma_a_mps2: 8.0
    sigma_alpha_radps2: 1.0
  search:
    max_box_px: 600
