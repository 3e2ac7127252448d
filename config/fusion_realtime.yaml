# The realtime profile's SGBM fusion (a fuse_sgbm_config file: overrides of config/train.yaml's proxy tests,
# and of config/fusion.yaml's sgbm_select and planes). One SGBM run on the grey views at half resolution (a
# quarter of the pixels, half the range, one channel: about a fifth of full SGBM's time at 1242x375), its matches kept where
# OpenCV's own checks (uniqueness, disp12MaxDiff, speckles) and the proxy tests (min_disparity, edge_margin)
# pass; no mirrored left-right check (a second run), no census-cost choice (a third), no planes (the
# segmentation). Block 3 and uniqueness 30 were the best of a grid on the synthetic scenes (the 20 held-out street
# scenes and 40 scenes through the camera model); the resolution, the grey images and no left-right check, of the
# variants that fit realtime's budget; whether realtime fuses at all was decided on the real set (docs/EXPERIMENTS.md,
# "SGBM at half resolution in realtime").
resolution: 0.5
lr_tolerance: 0.0
block_size: 3
uniqueness: 30
grey: true
sgbm_select:
  enabled: false
planes:
  enabled: false
