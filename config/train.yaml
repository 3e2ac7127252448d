# Defaults of the CoT-Stereo trainer: python -m cot_stereo_ros.train [--config FILE] [--set key.sub=value ...]
# (cot_stereo_ros.training.trainer.train reads the same mapping). README "Training" explains the choices.
model:
  name: fast            # backbone, cot_stereo_ros.models.build_model(name, **options)
  options: null         # build kwargs (a mapping replacing config/models.yaml values), e.g. "{max_disp: 128}"
coteach:
  mode: coteach         # coteach (A + B) | single (no co-teaching) | supervised (smooth L1 on ground truth)
  swap: true            # Table 1 "Swap": A's losses use B's O and O~, and vice versa
  dynamic_threshold: true   # Table 1 "DT": O(O > R(T)) = 1
  photometric: true     # L_ph on/off
  smoothness: true      # L_sm on/off
  augmentation: true    # L_da on/off
  l1: 0.1               # smoothness weight (not in the paper)
  l2: 0.01              # data-augmentation weight (not in the paper; 0.1 measured to stall learning from scratch)
  l3: 0.0               # occluded-pixel prior (not in the paper): pixels dropped from L_ph held near a frozen copy of
                        # the initial network (smooth L1 weighted by O); 0: off
  proxy: 0.0            # proxy supervision (not in the paper; Tonioni et al. 2017): weight of smooth L1 on the
                        # confident SGBM matches of each training pair (section proxy below); 0: off
  alpha: 0.85           # SSIM / L1 balance of L_ph
  smooth_normalize: true    # divide D by its mean inside L_sm (scale-free l1)
  smooth_order: 1           # 1: the paper's first-order L_sm; 2: second-order (zero on slanted planes)
  mask_out_of_view: true    # drop pixels whose match x - d leaves the right image from L_ph
  occlusion: range       # range (range map, Wang et al. 2018) | lrcheck (left-right check) | union (either)
  grad_clip: 1.0        # max gradient norm per network (null: off)
  stage_weights: null   # supervised: loss weight per stage, coarse to fine, e.g. [0.5, 0.7, 1.0] (null: final only)
proxy:                  # confident classical matches, cot_stereo_ros.proxy.ProxyConfig (used when coteach.proxy > 0)
  num_disp: 192         # SGBM range (multiple of 16)
  block_size: 5
  uniqueness: 15        # SGBM uniqueness ratio, percent
  lr_tolerance: 1.0     # left-right check against SGBM on the mirrored pair, pixels (0: OpenCV's own check only)
  speckle_size: 200     # SGBM speckle filter window (pixels) and range
  speckle_range: 2
  min_disparity: 1.0    # drop matches below this (far field, sky)
  edge_margin: 2        # drop matches within this many px of a match more than edge_step px farther: the near
  edge_step: 3.0        # side of a depth edge, where SGBM widens the near surface (0: off)
  agree_network: null   # keep only matches the starting network agrees with within this many px (null: off)
  planes: false         # also label the pixels of image segments whose matches lie on a plane, by that plane
                        # (cot_stereo_ros.planes, config/fusion.yaml's planes settings)
  resolution: 1.0       # SGBM matches the views resized by this (0.5: a quarter of the pixels, half the range;
                        # the realtime profile's fusion), its matches scaled back; the tests stay in full-size px
  grey: false           # SGBM matches the grey images (one channel: about half the time) instead of the colour ones
schedule:
  epochs: 20            # T_max in epochs (used when steps is null)
  steps: null           # T_max in optimiser steps (wins over epochs)
  tau: 0.7              # R(T) = 1 - tau * min(T / T_k, 1)
  tk_fraction: 0.2      # T_k = tk_fraction * T_max
  threshold_unit: epoch # T counts epochs (paper) or steps
optim:
  lr: 1.0e-4            # Adam (paper)
  lr_final_ratio: 0.1   # exponential decay: lr * ratio ** (step / total_steps)
  betas: [0.9, 0.999]
  weight_decay: 0.0
  ema: null             # decay of a moving average of the weights (e.g. 0.98), validated and saved instead; null: off
augment:                # cot_stereo_ros.training.augment.AugmentConfig: the transform of L_da (co-teaching and single
                        # modes); supervised batches do not use it (their realism is the camera section)
  spatial: true
  scale: [0.8, 1.25]    # log-uniform shared zoom (in and out: see augment.py)
  aspect: 0.05
  shift: 4.0
  flip: 0.5
  occlusion: true
  patches: 3
  patch_prob: 0.5
  patch_size: [0.05, 0.2]
  appearance: true
  brightness: 0.1
  contrast: 0.2
  saturation: 0.2
  gamma: [0.8, 1.25]
  blur_prob: 0.3
  blur_sigma: [0.3, 1.2]
  noise: 0.02
  gain: 0.05
  max_disp: null        # null: the network's max_disp
camera:                 # camera realism of supervised batches, cot_stereo_ros.training.camera (supervised mode)
  enabled: false
  grey_prob: 0.2        # both views to luminance (mono cameras, ETH3D)
  misalign_prob: 0.5    # right view shifted vertically (imperfect rectification) ...
  misalign_px: 0.5      # ... by up to this many pixels
  gain: 0.15            # per-view exposure: gain in [1/(1+g), 1+g]
  gamma: 0.15           # per-view gamma in [1/(1+g), 1+g]
  vignetting: 0.3       # per-view 1 - k r^2, k up to this
  blur_prob: 0.3        # per-view defocus ...
  blur_sigma: 1.2       # ... Gaussian sigma up to this (px)
  shot: 0.03            # shot noise std at full scale (times sqrt(I))
  read: 0.01            # read noise std
  jpeg_prob: 0.3        # both views JPEG-compressed ...
  jpeg_quality: [60, 95]  # ... at one quality in this range
data:
  batch_size: 4         # pairs per process and step
  crop: [256, 512]      # random shared crop (H, W) of both views; null: full images
  workers: 2            # DataLoader worker processes (0: load in the training process)
  zoom: null            # [low, high]: each sample resized by a log-uniform factor before its crop, disparity
                        # scaled with it (cot_stereo_ros.training.zoom; raised where the crop would not fit); null: off
  zoom_stretch: 0.0     # x and y factors differ by up to this (sx = s * a, sy = s / a, a in [1 / (1 + v), 1 + v])
budget:
  time_s: null          # stop after this many seconds of this invocation (null: no limit)
  steps: null           # stop at this global step (null: T_max)
  replan_at: null       # at this step of a fresh run with time_s: re-plan T_max (schedule.steps) to fill
                        # time_s at the speed of the run's own steps so far (null: off; train_from_bag's auto sets it)
  replan_tolerance: 0.05  # ... unless the new length is within this share of the old
  max_steps: null       # ... and never above this many steps (null: no cap)
checkpoint:
  every: 500            # full training state (both networks, optimisers, step) every N steps
log:
  every: 10             # CSV / TensorBoard row every N steps
  val_every: 500        # validation (EPE, D1) every N steps when a validation set has ground truth
  val_at_start: true
  progress: true        # tqdm bar (loss, pairs/s, ETA)
  tensorboard: true
init:
  noise: 0.01           # from a checkpoint: B = A + noise * std(param) * N(0, 1) per tensor
seed: 0
device: auto            # auto | cpu | cuda | cuda:N
dataset:                # what the CLI (python -m cot_stereo_ros.train) trains on; train() takes datasets
  source: synthetic     # synthetic (procedural scenes, synthetic/scenes.py) | a dataset folder | a list of folders
  layout: null          # folder layout (datasets.readers), null: detect
  pairs: 200            # synthetic: scenes in the training set
  val_pairs: 8          # synthetic: held-out scenes (seed + 1); folder(s): the last N pairs of the last one
  seed: 0               # synthetic scene seed
  domain: null          # synthetic domain preset (default | shifted)
  synthetic: null       # overrides of config/synthetic.yaml, e.g. "{render_scale: 0.5}"
  proxy_sources: []     # folders of real pairs (images only) trained on with confident SGBM matches as targets
                        # (section proxy), beside the sources above (supervised mode)
  proxy_repeat: 1       # each proxy source appears this many times in the mix (weights real against synthetic)
