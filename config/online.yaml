# Online adaptation inside disparity_node (cot_stereo_ros.adaptation.online), used when the node's
# adapt.enabled is true. The node's adapt.* parameters (share of compute, frame rate, lr, saving) are in
# config/disparity_node.yaml; the learner's own settings are here. Its training step is the
# train_from_bag recipe (config/train_from_bag.yaml, section train) with the overrides under `train`.
reservoir:
  capacity: 24          # training pairs kept in memory ...
  recent_share: 0.5     # ... half of them the newest, the rest a uniform sample of everything older
  held_out: 4           # pairs kept aside for the check before each hand-over (never trained on)
  held_out_every: 5     # every 5th admitted pair goes to the held-out set
  min_change: 1.0       # a pair this close to the last admitted one (mean grey-level change) is not admitted
  min_train_pairs: 4    # no step before the reservoir holds this many training pairs
step:
  batch_size: 1         # pairs per step
  crop: [256, 512]      # random window of each pair (smaller images are used whole)
  threshold_steps: 1000 # the dynamic occlusion threshold R falls over the first tk_fraction of this many steps
  steps_per_admission: 4  # admit the newest offered frame after this many steps (its SGBM labels cost ~2-3 steps)
  yield_s: 0.1          # a step waits up to this long for a frame in progress or waiting, then takes its turn
check:
  every_steps: 25       # candidate weights are checked (and, if no worse, handed over) every this many steps
  tolerance: 0.002      # held-out photometric error may rise above the weights in use by at most this fraction (noise) ...
  lr_failure_tolerance: 0.02   # ... and the fraction of pixels failing the left-right check above the starting weights' by at most this
  proxy_tolerance: 0.5  # ... and the D1 (%) against the held-out pairs' SGBM proxy labels above both by at most this many
                        # points (null: not judged); the photometric figures alone passed a diverged network on a
                        # hazy camera (docs/EXPERIMENTS.md, "the held-out check against SGBM's confident matches")
  max_failures: 5       # this many refused candidates in a row pause adaptation (adapt.reset or re-enabling resumes)
seed: 0
gil_switch_interval_s: 0.0005  # the process's thread switch interval while learning (Python's default 5 ms
                               # lets the callbacks' Python stall each step; docs/EXPERIMENTS.md)
train:                  # overrides of train_from_bag's recipe for the online step
  coteach:              # one network on confident SGBM matches alone: in equal time it gained as much as
    mode: single        # co-teaching on the real drive with half the compute per step (docs/EXPERIMENTS.md,
    photometric: false  # "Adaptation on real images": proxy only 7.06 -> 5.92 KITTI D1 in 5 min, co-teaching
    l3: 0.0             # + proxy 6.27); no right-view pass and no prior network per step
  optim:
    ema: 0.98           # hand over the moving average of the learner's weights (as train_from_bag)
