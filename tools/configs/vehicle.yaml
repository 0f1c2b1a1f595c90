# A motion prior for a camera on a car (KITTI-like: ~12 m/s forward at 10 Hz, slow turns).
# A vehicle turns slowly (small angular acceleration) but may move fast from the first
# frame (large initial velocity uncertainty, larger linear acceleration).
#   monoslam run ../shared/data/kitti06_clip --config tools/configs/vehicle.yaml --seed N
# Since the first interval's velocity is measured (filters/first_motion.py, predicted
# without process noise) the defaults track the 51-frame KITTI 06 clip as well as this
# file does (defaults: median 0.29 % over seeds 0-19, worst 0.58 %), and this file is
# worse on hand-held data; it stays as an option for a vehicle camera.
# Measured with `monoslam run DATASET --config tools/configs/vehicle.yaml --seed N --json
# --no-keyframe-map` (ATE, Sim(3), % of path):
#   KITTI seeds 0-9    0.22, 0.21, 0.39, 0.34, 0.26, 0.54, 0.29, 0.28, 0.13, 0.31 (0 re-inits)
#   KITTI seeds 10-19  0.51, 0.40, 0.59, 0.41, 0.26, 0.24, 0.44, 0.71, 0.28, 0.18 (0 re-inits)
#   TUM teddy seeds 0-2  2.62, 3.75, 2.38 (the defaults: 0.58, 0.74, 0.59)
# The agile hand-held model of the defaults (motion.agile_model) is off here: a vehicle
# prior is narrow on purpose, and its agile twin (16 m/s^2, 2 rad/s^2) gave KITTI median
# 0.32 % (worst 0.80 %) and teddy 1.98, 3.12, 19.6 % over the same seeds.
# motion.multiple_model (motion_models.py) weighs a vehicle model like this one against
# the hand-held (and agile) ones by the images. At 10 Hz it is no better than this file;
# below 10 Hz it is (KITTI every 2nd / 3rd frame, seeds 0-9, medians 0.55 / 5.3 % against
# this file's 2.7 / 13.9 %; README, Real sequences).
frontend:
  sigma_v_init_mps: 1.0
  motion:
    sigma_a_mps2: 8.0
    sigma_alpha_radps2: 1.0
    agile_model: false
  search:
    max_box_px: 600
