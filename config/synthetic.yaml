# Procedural driving-like stereo scenes (cot_stereo_ros.synthetic.scenes).
# Lengths in metres, angles in degrees; a two-element list [lo, hi] is drawn uniformly per scene
# (integers for counts). Pass overrides as a nested dict: render_pair(seed, {"rig": {"width": 320}}).
rig:
  width: 1242
  height: 375
  f: 720.0
  baseline: 0.54
  cx: null            # null: image centre ((width - 1) / 2)
  cy: null            # null: image centre ((height - 1) / 2)
render_scale: 1.0     # render at this fraction of the rig resolution (f, cx, cy, size scale; baseline not)
max_disparity: 160.0  # at render_scale 1: nothing is placed nearer than f * baseline / max_disparity
texture_size: 256     # procedural tile size (photos keep up to twice this)
photo_dirs: []        # folders of photographs whose square crops join the photo textures (e.g. a drive's frames)
lod_bias: 0.25        # mip level bias (> 0 slightly blurrier, less aliasing between views)
threads: 2            # render the two views in parallel threads (1: sequential)
camera:
  height: [1.5, 1.8]
  pitch_deg: [-1.5, 1.5]
  roll_deg: [-1.0, 1.0]
scene:
  far: 110.0                 # street objects are placed up to this distance
  backdrop_distance: [250.0, 450.0]
  road_half_width: [3.5, 8.0]
  sidewalk_width: [1.5, 4.0]
  curb_height: [0.08, 0.2]
  building_setback: [0.0, 6.0]
  building_height: [4.0, 25.0]
  building_length: [5.0, 25.0]
  building_depth: [6.0, 15.0]
  building_gap_prob: 0.25
  cross_buildings: [0, 3]    # fronto-parallel buildings across the street, far away
  cars: [2, 9]               # in the lanes
  parked_cars: [2, 10]       # along the curbs
  poles: [3, 12]
  signs_prob: 0.5            # a pole carries a sign
  trees: [0, 8]
  fences: [0, 3]
  wires: [0, 3]
  clutter: [2, 8]            # billboards and boxes on the sidewalks
  floating: [0, 4]           # randomly posed textured planes in the air (Scene Flow style)
  lane_markings_prob: 0.8
shapes:               # the street world's object shapes (metres; angles in radians; [lo, hi] drawn per object)
  lane_width: [2.8, 3.6]
  marking_period: [6.0, 12.0]      # dashed lane markings: period and duty cycle
  marking_duty: [0.3, 0.6]
  building_spacing: [0.0, 2.0]     # gap between neighbouring buildings
  cross_building: {near: 0.45, width: [10.0, 40.0], depth: 10.0, beyond_road: 15.0, yaw: [-0.3, 0.3]}  # near: x far
  yaw: [0.0, 1.5]                  # poles, trunks, crates
  car: {width: [1.6, 2.0], length: [3.8, 5.0], clearance: [0.15, 0.3], body_height: [0.6, 0.9],
        cabin_height: [0.4, 0.6], cabin_offset: [-0.5, 0.2], cabin_length: [0.45, 0.6],   # cabin_length: x car length
        lane_jitter: [-0.4, 0.4], lane_yaw: [-0.08, 0.08], parked_inset: [1.0, 1.3], parked_yaw: [-0.15, 0.15]}
  pole: {kerb_gap: 0.3, thickness: [0.06, 0.3], height: [2.5, 9.0]}
  sign: {width: [0.4, 1.4], height: [0.4, 1.2], raise: [0.0, 1.0], yaw: [-0.5, 0.5]}
  tree: {kerb_gap: 0.5, beyond_sidewalk: 3.0, trunk: [0.15, 0.5], trunk_height: [2.0, 4.0], crown_width: [2.0, 6.0],
         crown_height: [2.0, 5.0], crown_yaw: [[-0.6, 0.6], [0.9, 2.2]]}   # two crossed crown planes
  fence: {length: [4.0, 30.0], height: [0.8, 2.0], spacing: [0.12, 0.4], bar: [0.025, 0.07], rail: [0.03, 0.08]}
  wire: {height: [5.0, 9.0], thickness: [0.015, 0.05], sag: [-0.05, 0.05], slant: [-0.3, 0.3]}   # sag, slant: slopes
  clutter: {kerb_gap: 0.3, beyond_sidewalk: 2.0, box_prob: 0.5, box: [0.4, 1.5], billboard_width: [1.0, 4.0],
            billboard_height: [0.8, 3.0], raise: [0.0, 1.5], billboard_yaw: [-0.8, 0.8]}
  floating: {max_depth: 35.0, size: [0.4, 3.0], across: [-0.35, 0.35], up: [-0.3, 0.1]}   # across, up: x depth
  backdrop_height: [0.03, 0.12]    # hills / tree line, x its distance
  ridge: {base: [0.4, 0.7], harmonics: 4, amplitude: [0.05, 0.2], frequency: [0.5, 2.0], phase: [0.0, 6.3]}  # x height
  behind_camera: 30.0              # the road, sidewalks and buildings start this far behind the camera
family: street        # street (the driving world) | objects (Scene Flow-like: random objects at random poses)
objects:              # the objects family (FlyingThings3D-like): every object a closed set of planes
  count: [20, 50]            # objects per scene
  max_disparity: 185.0       # nearest object at f * baseline / this (close range, up to the network's range)
  far: 40.0                  # objects are placed (log-uniform depth) up to this distance
  background_distance: [12.0, 80.0]   # a large slanted textured wall behind everything
  floor_prob: 0.5            # a ground plane under the objects
  size: [0.05, 0.4]          # object extent as a fraction of its depth (angular size)
  kinds: {box: 0.35, plane: 0.25, prism: 0.25, rod: 0.15}   # rod: a thin long box; prism: an 8-sided cylinder
  rod_thickness: [0.003, 0.015]  # fraction of depth
  flat_prob: 0.25            # an object gets a flat, low-texture material
  floor_depth: [1.0, 3.0]    # the floor plane this far below the cameras
  box_sides: [0.3, 1.0]      # each side, x the object's extent
  rod_length: [1.5, 4.0]     # x the extent
  prism_radius: [0.2, 0.5]   # x the extent
  prism_height: [0.4, 1.2]
  plane_sides: [0.4, 1.5]
  wall_flat_prob: 0.0        # the wall gets a flat, textureless material (light or dark: Middlebury's walls, curtains)
  wall_flat_brightness: [0.08, 1.0]  # log-uniform multiplier of a flat wall's colour
  shelves: [0, 0]            # horizontal boards along the wall (shelves, ledges): count per scene
  shelf_thickness: [0.005, 0.03]   # x the wall's distance
  shelf_depth: [0.03, 0.25]        # how far a board stands out of the wall, x its distance
  shelf_width: [0.3, 1.6]          # x the visible half-width of the wall
  shelf_flat_prob: 0.5             # a board gets a flat, textureless material
domain: default       # which entry of `domains` is merged over the settings below
domains:
  default: {}
  shifted:            # another day, other cameras: to test adaptation
    appearance:
      sun_elevation_deg: [5.0, 18.0]
      ambient: [0.2, 0.35]
      sun_intensity: [0.7, 1.0]
      light_tint: [1.15, 0.95, 0.75]
      sky_top: [0.55, 0.45, 0.55]
      sky_horizon: [0.95, 0.7, 0.5]
      photo_prob: 0.75
      saturation: [0.3, 0.8]
      textures:
        road: [proc:asphalt, photo:gravel, proc:noise]
        sidewalk: [proc:pavement, photo:gravel, proc:noise, proc:tiles]
        building: [photo, proc:bricks, proc:noise, proc:stripes]
    photometric:
      exposure: [0.6, 1.4]
      gain: [0.8, 1.0, 1.25]    # per-channel gain of both cameras (a bluish sensor)
      right_gain_std: 0.12
      right_exposure: [0.75, 1.25]
      vignetting: [0.25, 0.55]
      blur_sigma: [0.4, 1.1]
      noise_sigma: [2.0, 5.0]
      gamma: [0.75, 1.3]
appearance:
  sun_elevation_deg: [25.0, 70.0]
  sun_azimuth_deg: [-180.0, 180.0]
  ambient: [0.35, 0.55]
  sun_intensity: [0.45, 0.75]
  light_tint: [1.0, 1.0, 1.0]
  sky_top: [0.35, 0.55, 0.85]
  sky_horizon: [0.8, 0.85, 0.92]
  photo_prob: 0.45           # probability that a surface takes a photograph instead of its class list
  saturation: [0.5, 1.05]    # per-surface colour saturation
  brightness: [0.7, 1.25]    # per-surface brightness
  tint_std: 0.08             # per-surface per-channel tint
  gloss: {vehicle: 0, glass: 0, clutter: 0, floating: 0, building: 0}
                             # per surface class: share (or [lo, hi]) of a mirror reflection of the sky and ground,
                             # view-dependent like car paint and glass (e.g. --set "appearance.gloss.glass=[0.3, 0.8]");
                             # 0 by default: the held-out scenes stay as they were. Training on glossy scenes made
                             # every real-set figure worse (docs/EXPERIMENTS.md, "glossy surfaces"): for robustness tests
  texture_density: [40.0, 160.0]   # texels per metre, times density_scale of the surface class
  density_scale: {building: 0.3, backdrop: 0.08, clutter: 0.5, floating: 0.6, sign: 1.0, vehicle: 0.5,
                  road: 1.0, sidewalk: 0.8, verge: 0.8, vegetation: 1.0, pole: 1.0, bark: 1.0, glass: 0.5, tyre: 1.0}
  textures:                  # per surface class: texture patterns (proc:<kind>, photo:<name>, photo)
    road: [proc:asphalt, proc:asphalt, proc:asphalt, photo:gravel]
    sidewalk: [proc:pavement, proc:tiles, proc:bricks, proc:asphalt, photo:gravel]
    verge: [proc:foliage, photo:grass, photo:gravel, proc:noise]
    building: [proc:facade, proc:facade, proc:bricks, proc:noise, proc:flat, proc:stripes, photo]
    vehicle: [proc:paint, proc:paint, proc:flat, proc:noise]
    glass: [proc:glass]
    tyre: [proc:glass, proc:flat]
    pole: [proc:paint, proc:flat, proc:stripes, proc:noise]
    sign: [photo, proc:stripes, proc:checker, photo:text, photo:page]
    vegetation: [proc:foliage, photo:grass]
    bark: [proc:noise, photo:brick, proc:stripes]
    clutter: [photo, proc:stripes, proc:checker, proc:noise, proc:flat, proc:tiles]
    backdrop: [proc:foliage, proc:noise, photo:grass]
    clouds: [proc:clouds]
photometric:
  exposure: [0.85, 1.15]
  gain: [1.0, 1.0, 1.0]
  white_balance_std: 0.05    # per-scene per-channel gain of both cameras (colour cast)
  right_gain_std: 0.04       # std of the per-channel right/left gain ratio
  right_exposure: [0.92, 1.08]
  vignetting: [0.0, 0.3]     # brightness loss at the image corner, per camera
  blur_sigma: [0.0, 0.6]     # Gaussian blur per camera (pixels at render_scale 1)
  noise_sigma: [0.5, 2.5]    # Gaussian noise per camera, 8-bit levels
  gamma: [0.9, 1.1]
drive:
  fps: 10.0
  speed: [6.0, 14.0]         # m/s along the road
  yaw_amplitude_deg: [0.0, 2.5]
  yaw_period_s: [4.0, 10.0]
  lateral_amplitude: [0.0, 0.6]
  car_speed: [-2.0, 10.0]    # lane cars move along the road (relative to the world)
