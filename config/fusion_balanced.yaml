# The balanced profile's SGBM fusion (a fuse_sgbm_config file: overrides of config/train.yaml's proxy tests, and of
# config/fusion.yaml's sgbm_select and planes). SGBM on the colour views at half resolution (a quarter of the pixels,
# half the range), twice: the mirrored run is the left-right check within 1 px; its matches kept where the proxy
# tests pass; no census-cost choice, no planes. Block 3 and uniqueness 30 were the best on the 20 held-out synthetic
# street scenes of the variants tried (grey or colour views, block 3 or 5, uniqueness 15-40, with or without the
# mirrored check; StereoBM, this profile's fusion before, was behind them there and on every real group but
# Motorcycle): docs/EXPERIMENTS.md, "SGBM at half resolution in balanced".
resolution: 0.5
block_size: 3
uniqueness: 30
lr_tolerance: 1.0
sgbm_select:
  enabled: false
planes:
  enabled: false
