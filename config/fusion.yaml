# Classical matches fused into the network's output by the engine (cot_stereo_ros.confident): where a
# classical matcher is confident, its match replaces the network's disparity; the network fills the rest.
# fuse_sgbm (profile accurate) uses the proxy labels' SGBM tests: config/train.yaml, section proxy.
# fuse_bm (profile balanced) uses OpenCV StereoBM on the grey images, one run with its own checks, below.
# The settings were chosen on the 20 held-out synthetic street scenes (docs/EXPERIMENTS.md, "StereoBM's
# confident matches"); the real development set only reports them.
# With the left-right fill (fill_inconsistent): "after" fills the network's inconsistent pixels once the
# confident matches are in place, so that they are fill sources too; "before" fills from the network's
# consistent pixels alone (docs/EXPERIMENTS.md, "the left-right fill after the fusion").
fill_order: after
bm:
  num_disp: 192           # StereoBM range (a multiple of 16; cut to the image width)
  block_size: 7           # odd, 5..255 (7 beat 5, 9, 11 and 15 on the synthetic scenes)
  uniqueness: 15          # the best match beats the second best by this percent
  texture_threshold: 10   # no match where the block's texture (prefiltered) is below this
  lr_tolerance: 1         # OpenCV's left-right check (disp12MaxDiff), pixels; -1: off
  speckle_size: 100       # speckle filter window (pixels) and range (disparity x 16)
  speckle_range: 32
  min_disparity: 1.0      # drop matches below this (far field, sky)
# Where SGBM is not confident (fuse_sgbm, profile accurate): SGBM's unfiltered match (no uniqueness or
# speckle filter; a third SGBM run) replaces the network's disparity where its census cost is clearly
# lower (cot_stereo_ros.census). window and ratio: the best of bench/bench_select.py's grid on 40 synthetic
# scenes through the camera model; level on the clean street scenes, better on every real group
# (docs/EXPERIMENTS.md, "choosing by the census cost").
sgbm_select:
  enabled: true
  census_radius: 3        # census window 7x7 (48 bits), 1..3
  window: 13              # box over which the per-pixel Hamming distance is averaged (odd)
  ratio: 0.7              # SGBM's cost must be below this fraction of the network's
  min_gap: 3.0            # only where the two disagree by more than this many px (D1's threshold)
# The fusion's last step (cot_stereo_ros.planes): the left image cut into segments of uniform colour
# (Felzenszwalb-Huttenlocher, scikit-image); in each, a plane fitted to the confident matches (robust least
# squares); where most matches lie on it, it replaces the disparity of the segment's other pixels (the
# network's, the fill's) that differ from it by more than min_gap. Chosen on the synthetic scenes
# (bench/bench_planes.py; docs/EXPERIMENTS.md, "planes of image segments"); the real set reports it.
planes:
  enabled: true
  resolution: 1.0         # segment the left image resized by this (0.5: faster, coarser) ...
  max_pixels: 600000      # ... or by less, to at most this many pixels (1242x375 is 466k; 1920x1080 goes to 0.54)
  scale: 100              # Felzenszwalb's scale: larger, bigger segments
  sigma: 0.8              # smoothing before segmenting, px
  min_size: 25            # smallest segment, px
  min_matches: 60         # a segment needs this many confident matches ...
  min_share: 0.05         # ... covering this share of its pixels
  inlier_px: 1.0          # a match this close to the plane is an inlier ...
  min_inliers: 0.6        # ... and the plane holds where this share of the matches are
  min_gap: 1.0            # replace only where the disparity differs from the plane by more, px
  cauchy_px: 2.0          # scale of the robust fit's Cauchy weights, px
  iterations: 6           # reweighted least-squares rounds
