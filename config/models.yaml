# Build defaults of each backbone: build_model(name) uses this section, keyword arguments override.
# Checkpoints store their full build config, so changing these never breaks an existing file.
fast:
  max_disp: 192            # pixels at full resolution (cost volume: max_disp / 8 levels at 1/8)
  channels: [32, 32]       # feature channels at 1/4 (4x4 patchify stem) and 1/8
  groups: 8                # group-wise correlation groups (cost volume: D x groups x H/8 x W/8)
  agg_channels: [16, 16]   # level-shared 2D aggregation channels at 1/8 and 1/16
  match_channels: 16       # channels of the 1/4 features used for local matching
  refine_channels: 16      # 1/4 refinement channels (also predict the convex-upsampling masks)
  refine_radius: 2         # local matching offsets -R..R (1/4 px) around the coarse estimate
  refine_dilations: [1, 2] # one residual block per entry
  feature_dilations: []    # dilated residual branches on the 1/8 features (more context for matching)
  convex_factor: 2         # convex upsampling from 1/4 by 2 then bilinear x2 (4: convex all the way)
  context_channels: 16     # 1/8 context propagation (fills textureless regions from their surroundings)
  context_dilations: [1, 2, 4, 8]  # one residual block per entry; [] = no context stage
  volume_context_channels: 0       # 1/8 context that also sees the matching distribution; 0 = off
  volume_context_dilations: [1, 2, 4, 8]
leastereo:
  max_disp: 192            # multiple of 12; 192 = the published network
  filter_multiplier: 8
  build_unused_heads: false  # true: also build the reference's never-run heads (1,809,778 params)
