# Defaults of python -m cot_stereo_ros.train_from_bag BAG [BAG ...] (flags override; --set key.sub=value too).
# The trainer's own settings come from config/train.yaml; the `train` section below overrides them
# for adaptation from a drive (a CPU-sized budget starting from the shipped weights).
topics:
  left: null            # image topics; null: discovered by name (left/right, image_2/image_3, cam0/cam1, ...)
  right: null
  left_info: null       # camera_info topics; null: the camera_info beside each image topic
  right_info: null
sync:
  mode: approximate     # exact | approximate (stamps within tolerance_s; exact stamps match too)
  tolerance_s: 0.01
  queue_size: 10
rectify: auto           # auto (when camera_info says raw) | always | never
select:
  start_s: null         # seconds from the start of the bag
  end_s: null
  rate_hz: 2.0          # keep at most this many pairs per second (null: all)
  min_change: 1.0       # skip pairs whose left image differs from the last kept one by less (grey levels)
  max_pairs: 400        # at most this many pairs (null: no limit) ...
  spread: true          # ... spread over the whole time range: where rate_hz would give more, the rate is lowered
                        # to fit (false: stop after the first max_pairs, the drive's first minutes)
scale: 1.0              # resize the rectified pairs before caching (e.g. 0.5 for faster training)
cache: null             # pair cache folder; null: $COT_STEREO_CACHE or ~/.cache/cot_stereo_ros/pairs
init: default           # default (shipped weights) | scratch | a checkpoint path
val_fraction: 0.1       # the end of the drive held out for the before/after report
blend: 0.5              # the output network: (1 - blend) x the starting weights + blend x the trained ones (WiSE-FT,
                        # a weight-space interpolation); 1.0: the trained weights as they are. On the real protocol 0.5
                        # beat 1.0 on the drive's camera (other scenes) and lost far less on other cameras; 1.0 is
                        # better on the very images trained on (docs/BENCHMARKS.md, "Adaptation on real images")
safety:                 # never ship a worse network silently (--keep-worse overrides)
  tolerance: 0.0        # the adapted weights are kept only if the held-out photometric error rises by at most this
                        # fraction (0.0: it must not rise); otherwise OUT/adapted.pt holds the starting weights
  proxy_tolerance: 0.5  # ... and the held-out D1 (%) against SGBM's confident matches (proxy labels of the held-out
                        # pairs) by at most this many points (null: not judged); it falls in every adaptation
                        # measured (docs/EXPERIMENTS.md, "the held-out check against SGBM's confident matches")
report:
  figure_pairs: 3       # held-out pairs shown in before_after.png
  eval_pairs: 20        # held-out pairs used for the photometric error (the first N)
steps: auto             # optimiser steps; auto: as many as fit in time_budget_s at the speed of a
                        # 5-step calibration run on this machine (printed), between min_steps and max_steps
time_budget_s: 900      # training time budget (15 min); training also stops when it runs out
min_steps: 1
max_steps: 3000         # a cap on what --time-budget allows; 15 min on 2 cores run 330-1250 co-teaching steps
                        # (docs/BENCHMARKS.md, "Adaptation on real images"); with --init scratch give --steps N
max_passes: 120         # and at most this many passes over each training pair (steps <= max_passes x pairs /
                        # batch; null: no such cap). On the 11 pairs of a short drive more steps stop paying: 650
                        # and 1,249 steps both gave KITTI 2012 4.14-4.15, and ETH3D 3.39 against 3.63
                        # (docs/BENCHMARKS.md, "Adaptation on real images", the step cap); a long drive is not capped
train:                  # overrides of config/train.yaml (schedule.steps / budget.time_s come from above)
  coteach:              # co-teaching of A and B (swap, dynamic threshold) on L_ph: chosen by experiment, see
    smoothness: false   # docs/EXPERIMENTS.md "Adaptation": from pretrained weights L_sm and L_da (above all
    augmentation: false # its noise patches) raised D1; L_ph alone (Table 1 row d) did least harm, and with
    occlusion: union    # the union occlusion mask (range map or left-right check) and a weight average it
    l3: 0.1             # lowered D1 on held-out shifted scenes; the occluded-pixel prior (best of 0.1 / 1.0)
                        # holds the pixels L_ph cannot see near the starting network (without it they drift)
    proxy: 1.0          # confident SGBM matches as sparse targets (section proxy of config/train.yaml): on real
                        # drives they are what lowers D1 (docs/BENCHMARKS.md "Adaptation on real images": KITTI
                        # 2012 7.06 -> 5.68 % in 15 min, co-teaching on L_ph alone 7.3 -> 6.7 in 17 min)
  optim:
    lr: 1.0e-4          # the paper's rate
    lr_final_ratio: 0.01  # decay to 1 %: best of 1.0 / 0.1 / 0.01 on the shifted drive (docs/EXPERIMENTS.md)
    ema: 0.98           # save the moving average of the weights (damps small-batch noise)
  data:
    batch_size: 2
    crop: [256, 512]    # cut to the images where they are smaller; 320x1024 (2.5x fewer steps) was better on the
                        # driving case (KITTI 2012 4.08 against 4.15 at 15 min) and worse in test-time adaptation on
                        # ETH3D (3.33 against 3.10 at 5 min): docs/BENCHMARKS.md, "Adaptation on real images"
    workers: 0
  log:
    every: 5
    val_at_start: false
    tensorboard: false
  checkpoint:
    every: 100
