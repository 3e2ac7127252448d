# Classical matches fused into the network's output by the engine (cot_stereo_ros.confident): where a
# classical matcher is confident, its match replaces the network's disparity; the network fills the rest.
# fuse_sgbm (profile accurate) uses the proxy labels' SGBM tests: config/train.yaml, section proxy.
# fuse_bm (profile balanced) uses OpenCV StereoBM on the grey images, one run with its own checks, below.
# The settings were chosen on the 20 held-out synthetic street scenes (docs/EXPERIMENTS.md, "StereoBM's
# confident matches"); the real development set only reports them.
bm:
  num_disp: 192           # StereoBM range (a multiple of 16; cut to the image width)
  block_size: 7           # odd, 5..255 (7 beat 5, 9, 11 and 15 on the synthetic scenes)
  uniqueness: 15          # the best match beats the second best by this percent
  texture_threshold: 10   # no match where the block's texture (prefiltered) is below this
  lr_tolerance: 1         # OpenCV's left-right check (disp12MaxDiff), pixels; -1: off
  speckle_size: 100       # speckle filter window (pixels) and range (disparity x 16)
  speckle_range: 32
  min_disparity: 1.0      # drop matches below this (far field, sky)
