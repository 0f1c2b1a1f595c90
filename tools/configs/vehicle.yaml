# A motion prior for a camera on a car (KITTI-like: ~12 m/s forward at 10 Hz, slow turns).
# A vehicle turns slowly (small angular acceleration) but may move fast from the first
# frame (large initial velocity uncertainty, larger linear acceleration).
#   monoslam run ../shared/data/kitti06_clip --config tools/configs/vehicle.yaml --seed N
# With the KLT search prior the defaults also track the KITTI clip (0 re-initialisations
# in most front-end seeds); neither reaches its accuracy reliably. Measured on the 51-frame
# KITTI 06 clip, front-end seeds 0-3 (ATE, Sim(3), % of the 59.9 m path):
#   this file  16.9 (1 re-init), 0.39, 0.39, 7.0
#   defaults   13.2, 0.93, 6.7, 10.5 (0 re-inits)
# On TUM teddy this file gives 7.8, 6.4, 7.7, 2.4 % (defaults 0.78, 0.89, 0.74, 1.05 %):
# it is not a default. motion.multiple_model (motion_models.py) weighs both priors by the
# images but was not reliably better on either sequence.
frontend:
  sigma_v_init_mps: 1.0
  motion:
    sigma_a_mps2: 8.0
    sigma_alpha_radps2: 1.0
  search:
    max_box_px: 600
