# Defaults of disparity_node. Every key is a ROS parameter (nested keys join with "."):
# override with `--ros-args -p scale:=0.5`, or pass a file like this one with
# `--ros-args --params-file my.yaml`. Descriptions and ranges: `ros2 param describe`.
disparity_node:
  ros__parameters:
    # --- model (read-only: fixed at start-up) ---
    profile: accurate         # accurate | balanced | realtime: sets scale, precision, fill_inconsistent,
                              # occlusion.method, fuse_sgbm and fuse_bm together (README "Profiles"); each given with -p overrides it
    checkpoint: ""            # "" = the shipped weights
    backend: torch            # torch | onnxruntime
    onnx_path: ""             # onnxruntime: an exported .onnx; "" = export on first use per image size
    device: cpu               # cpu | cuda | cuda:N | auto
    threads: 0                # CPU threads for inference; 0 = library default
    scale: 1.0                # inference scale in [0.1, 2] (above 1: upsampled); disparity is returned at input resolution
    precision: auto           # auto (fp16 on CUDA, fp32 on CPU) | fp32 | bf16 (CPUs with AVX512-BF16/AMX: faster) | fp16
    fill_inconsistent: true   # left-right check + background fill of failing pixels (costs the right-view pass)
    lr_blend: 0.5             # fill_inconsistent: right view's weight where the views agree (0 = left alone)
    fuse_sgbm: true           # SGBM's confident matches (and its census-chosen others) replace the network's disparity (three SGBM runs per frame),
                              # then planes fitted to them per image segment (config/fusion.yaml, planes; about 0.8 s per 1242x375 frame here)
    fuse_sgbm_config: ""      # YAML over config/train.yaml's proxy section (the confidence tests), and optionally
                              # sgbm_select: and planes: over config/fusion.yaml's; "" = shipped
    fuse_bm: false            # StereoBM's confident matches instead (one cheap run; config/fusion.yaml; profile balanced)
    image_transport: raw      # raw (Image) | compressed (CompressedImage on <topic>/compressed)
    # --- synchronisation (names as stereo_image_proc's disparity node; runtime) ---
    approximate_sync: false   # false: identical stamps; true: within the tolerance below
    approximate_sync_tolerance_seconds: 0.01
    queue_size: 5             # messages kept per input while waiting for a partner
    # --- outputs (runtime) ---
    lazy: true                # compute only outputs someone subscribes to
    outputs:
      disparity: true         # stereo_msgs/DisparityImage
      occlusion: true         # sensor_msgs/Image, 32FC1 probability or mono8 mask
      depth: true             # REP-118 32FC1 metres, NaN invalid
      points2: true           # organised PointCloud2, xyz + rgb
      disparity_image: false  # rgb8 colourised disparity for viewing
    occlusion:
      method: range           # range | lrcheck | union | none (read-only: fixed at start-up)
      format: probability     # probability (32FC1 in [0, 1]) | mask (mono8, 255 = occluded)
      threshold: 0.5          # probability at or above which a pixel is occluded (mask, masking)
      mask_disparity: false   # also invalidate occluded pixels in disparity, depth and points2
    point_cloud:
      rgb: true               # add the left image's colour to points2
    # --- input limits (runtime) ---
    max_pixels: 4000000       # skip frames larger than this (width x height; 4 MP covers automotive cameras); 0 = no limit
    # --- online adaptation (README "Online adaptation"; the learner's own settings: config/online.yaml) ---
    adapt:
      enabled: false          # adapt the network to these cameras while running (runtime; needs backend torch)
      max_share: 0.3          # largest share of wall-clock time the learner may take (runtime)
      every_n_frames: 5       # offer every n-th published frame to the learner's pair memory (runtime)
      lr: 2.0e-5              # learning rate (runtime); 1e-4, the offline rate without its decay, drifted (docs/EXPERIMENTS.md)
      save_path: ""           # write the weights in use here (checkpoint format) every save_every_s and at
                              # shutdown; start the next run from them with checkpoint:=<path>; "" = not saved
      save_every_s: 300.0     # (runtime)
      config: ""              # a YAML file overriding config/online.yaml (the learner's own settings); "" = shipped
      reset: false            # set true to return to the starting weights (it flips back to false)
    # --- observability ---
    diagnostics_period: 1.0   # seconds between /diagnostics messages (read-only)
    warn_throttle_seconds: 5.0
