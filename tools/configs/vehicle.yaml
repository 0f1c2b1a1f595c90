# A motion prior for a camera on a car (KITTI-like: ~12 m/s forward at 10 Hz, slow turns).
# A vehicle turns slowly (small angular acceleration) but may move fast from the first
# frame (large initial velocity uncertainty, larger linear acceleration).
#   monoslam run ../shared/data/kitti06_clip --config tools/configs/vehicle.yaml --seed N
# With the first-velocity estimate (filters/first_motion.py) this file is accurate on the
# 51-frame KITTI 06 clip, but it is worse on hand-held data, so it is not the default.
# Measured with `monoslam run DATASET --config tools/configs/vehicle.yaml --seed N --json
# --no-keyframe-map` (ATE, Sim(3), % of path):
#   KITTI seeds 0-9    0.20, 0.27, 0.20, 0.37, 0.41, 0.35, 0.56, 0.37, 0.36, 0.21 (0 re-inits)
#   KITTI seeds 10-19  0.14, 0.41, 0.19, 0.75, 0.22, 0.42, 0.15, 0.23, 0.29, 0.31 (0 re-inits)
#   TUM teddy seeds 0-2  1.99, 2.49, 2.13 (the defaults: 1.02, 1.13, 0.72)
# With the defaults KITTI has median 0.30 % over seeds 0-9 but single seeds at 4-23 %.
# motion.multiple_model (motion_models.py) weighs a vehicle model like this one against
# the hand-held one by the images; it was not reliably better on either sequence.
frontend:
  sigma_v_init_mps: 1.0
  motion:
    sigma_a_mps2: 8.0
    sigma_alpha_radps2: 1.0
  search:
    max_box_px: 600
