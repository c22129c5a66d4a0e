$schema: "https://json-schema.org/draft/2020-12/schema"
description: cubeseg workflow configuration (see config/README.md)
type: object
additionalProperties: false
required: [scans, photos, datasets]

$defs:
  name:
    type: string
    pattern: "^[A-Za-z0-9][A-Za-z0-9_-]*$"
    description: scan, photo-set and dataset names; letters, digits, '_' and '-' only
  synthetic_scan:
    type: object
    additionalProperties: false
    required: [seed]
    description: a procedural forest plot scanned by a simulated VZ-400-like TLS
    properties:
      seed: {type: integer, minimum: 0, description: scene and scanner seed}
      angular_step_deg: {type: number, exclusiveMinimum: 0, maximum: 2, default: 0.1, description: horizontal and vertical angular step of the scanner (the paper's is 0.04)}
      plot_radius_m: {type: number, exclusiveMinimum: 0, default: 40.0, description: radius of the plot around the scanner (poles stand within 15 m)}
      outer_radius_m: {type: [number, "null"], exclusiveMinimum: 0, default: null, description: "trees, shrubs and logs continue beyond the plot up to this radius; null: to max_range_m"}
      tree_density_per_ha: {type: number, minimum: 0, default: 420.0, description: conifer density (about 30 trees within 15 m at the default)}
      dbh_range_cm: {type: array, items: {type: number, exclusiveMinimum: 0}, minItems: 2, maxItems: 2, default: [10, 60], description: "stem diameter at breast height, uniform in this range"}
      height_range_m: {type: array, items: {type: number, exclusiveMinimum: 0}, minItems: 2, maxItems: 2, default: [10, 30], description: tree height range}
      max_lean_deg: {type: number, minimum: 0, maximum: 30, default: 4.0, description: largest stem lean from vertical}
      shrub_density_per_ha: {type: number, minimum: 0, default: 600.0, description: understory shrub density}
      n_poles: {type: integer, minimum: 0, default: 3, description: artificial poles in the scene (false-positive bait)}
      slope_deg: {type: number, minimum: 0, maximum: 30, default: 5.0, description: terrain slope}
      terrain_noise_m: {type: number, minimum: 0, default: 0.3, description: amplitude of terrain roughness}
      scanner_height_m: {type: number, exclusiveMinimum: 0, default: 1.5, description: scanner height above the ground}
      heading_deg: {type: [number, "null"], default: null, description: scanner heading; null draws one from the seed}
      station_xy_m: {type: array, items: {type: number}, minItems: 2, maxItems: 2, default: [0.0, 0.0], description: "where the station stands in the scene (m from the plot centre, within plot_radius_m, on free ground); scans of one seed from several stations see one forest, each in its own scanner frame unless frame is plot"}
      frame: {type: string, enum: [scanner, plot], default: scanner, description: "frame of the LAZ, the tree table and the pose file: scanner (scanner at the origin, x along its heading) or plot (the scene frame shared by the stations of one seed, origin at the plot centre; the points carry a simulated registration error)"}
      registration_sigma_m: {type: number, minimum: 0, default: 0.003, description: "frame plot only: standard deviation of the registration's translation error, per axis (m)"}
      registration_sigma_deg: {type: number, minimum: 0, default: 0.003, description: "frame plot only: standard deviation of the registration's rotation error about each of x, y and z (deg)"}
      vertical_fov_deg: {type: array, items: {type: number, minimum: -90, maximum: 90}, minItems: 2, maxItems: 2, default: [-40, 60], description: lowest and highest elevation scanned}
      range_noise_m: {type: number, minimum: 0, default: 0.005, description: standard deviation of range noise}
      max_range_m: {type: number, exclusiveMinimum: 0, default: 100.0, description: returns beyond this range are dropped}
      camera_shots: {type: integer, minimum: 0, default: 8, description: "shots of the scanner-mounted camera that colours the points, evenly spaced in azimuth (>= 3); 0: points take the true surface colour"}
      camera_offset_m: {type: array, items: {type: number}, minItems: 3, maxItems: 3, default: [0.0, 0.1, 0.12], description: "camera centre relative to the laser's centre, [forward, left, up] in the scanner head frame (m)"}
      camera_pixel_deg: {type: [number, "null"], minimum: 0.005, maximum: 2, default: null, description: "angular size of a camera pixel at the image centre; null: the angular step"}
      camera_exposure_ev: {type: array, items: {type: number, minimum: -4, maximum: 4}, minItems: 2, maxItems: 2, default: [-0.6, 0.6], description: "exposure of each shot (stops), uniform in this range"}
      camera_white_balance: {type: array, items: {type: number, minimum: 0.3, maximum: 3}, minItems: 2, maxItems: 2, default: [0.8, 1.2], description: "red and blue gains of each shot relative to green, each uniform in this range"}
      camera_gamma: {type: array, items: {type: number, minimum: 0.3, maximum: 3}, minItems: 2, maxItems: 2, default: [0.7, 1.5], description: "exponent of the camera's tone curve (one per scan, uniform in this range; > 1 darker mid-tones)"}
      camera_saturation: {type: array, items: {type: number, minimum: 0, maximum: 2}, minItems: 2, maxItems: 2, default: [0.55, 0.85], description: "colour saturation of the camera (one per scan, uniform in this range; 1 unchanged)"}
      camera_vignetting: {type: number, minimum: 0, maximum: 0.9, default: 0.35, description: light lost at the corners of a shot (0 none)}
      camera_misregistration_deg: {type: number, minimum: 0, maximum: 2, default: 0.2, description: "largest error of each shot's calibrated orientation (heading and pitch, uniform)"}
  synthetic_photos:
    type: object
    additionalProperties: false
    required: [seed]
    description: pinhole photos of procedural forests with stem masks
    properties:
      seed: {type: integer, minimum: 0, description: first seed; photo i uses scenes drawn from seed + i}
      count: {type: integer, minimum: 1, default: 150, description: number of photos}
      width: {type: integer, minimum: 32, default: 640, description: image width in pixels}
      height: {type: integer, minimum: 32, default: 480, description: image height in pixels}
      fov_deg: {type: array, items: {type: number, exclusiveMinimum: 0, exclusiveMaximum: 180}, minItems: 2, maxItems: 2, default: [50, 70], description: horizontal field of view range}
      max_pitch_deg: {type: number, minimum: 0, maximum: 45, default: 10.0, description: largest camera pitch up or down}
      exposure_ev: {type: array, items: {type: number, minimum: -4, maximum: 4}, minItems: 2, maxItems: 2, default: [-0.4, 0.4], description: "exposure of each photo (stops, uniform in this range; linear response clipped at 255)"}
  scan:
    type: object
    additionalProperties: false
    description: "a scan: either {synthetic: {...}} or {path: FILE, ...}"
    oneOf:
      - required: [synthetic]
        not: {required: [path]}
      - required: [path]
        not: {required: [synthetic]}
    properties:
      synthetic: {$ref: "#/$defs/synthetic_scan"}
      path: {type: string, description: "path to the scan file (LAS/LAZ, E57 or PTX; under resources/ by convention)"}
      origin: {type: array, items: {type: number}, minItems: 3, maxItems: 3, description: "scanner position in the file's coordinates (default [0, 0, 0]; a LAS/LAZ station of a plot must give it: its pose in the plot frame)"}
      yaw_deg: {type: number, default: 0.0, description: scanner heading in the file's coordinates (registered scans)}
      color: {type: string, enum: [rgb, intensity], default: rgb, description: rgb uses the scan's colour; intensity makes grey images from intensity}
      scan_index: {type: [integer, "null"], minimum: 0, default: null, description: "E57/PTX only: which scan of a multi-scan file; null expands every scan into NAME_INDEX"}
      bad_points: {type: string, enum: [error, invalid], default: error, description: "damaged points (a coordinate not finite, farther than 10 km from the scanner, outside the LAS header's bounding box or the E57 scan's bounds): error stops the spherical stage with their count; invalid marks them valid=false (kept in the labelled LAZ, never stem) and logs the count (docs/spherical.md)"}
  synthetic_plot:
    type: object
    required: [seed, stations_xy_m]
    description: "one synthetic forest scanned from several stations, each written in the plot frame (docs/plots.md); every key of a synthetic scan (synthetic_scan) but station_xy_m and frame"
    not: {anyOf: [{required: [station_xy_m]}, {required: [frame]}]}
    properties:
      seed: {type: integer, minimum: 0, description: scene and scanner seed}
      stations_xy_m:
        type: array
        minItems: 2
        items: {type: array, items: {type: number}, minItems: 2, maxItems: 2}
        description: "where the stations stand (m from the plot centre, within plot_radius_m, on free ground); station i becomes the scan NAME_i"
  plot:
    type: object
    additionalProperties: false
    description: "a plot of several registered stations: {stations: [scan names]}, {synthetic: {...}}, or one merged cloud {merged: {...}}"
    oneOf:
      - required: [synthetic]
        not: {anyOf: [{required: [stations]}, {required: [merged]}]}
      - required: [stations]
        not: {anyOf: [{required: [synthetic]}, {required: [merged]}]}
      - required: [merged]
        not: {anyOf: [{required: [synthetic]}, {required: [stations]}]}
    properties:
      merged:
        type: object
        additionalProperties: false
        description: "one merged (registered) cloud of the plot, labelled through virtual stations: viewpoints chosen from the cloud, each its own cube, z-buffer and inference (docs/plots.md)"
        oneOf:
          - required: [path]
            not: {required: [plot]}
          - required: [plot]
            not: {required: [path]}
        properties:
          path: {type: string, description: "the merged cloud (LAS/LAZ, in the plot frame)"}
          plot: {$ref: "#/$defs/name", description: "the stations of this plot (under plots), merged into one cloud by the workflow (results/plots/{plot}.merged.laz): the merged twin of a multi-station plot"}
          viewpoints: {type: integer, minimum: 1, maximum: 255, default: 9, description: "number of virtual stations chosen over the plot's free, well-covered ground"}
          viewpoint_height_m: {type: number, exclusiveMinimum: 0, default: 1.5, description: height of the virtual stations above the ground}
          color: {type: string, enum: [rgb, intensity], default: rgb, description: "rgb uses the cloud's colour; intensity makes grey images from intensity"}
          bad_points: {type: string, enum: [error, invalid], default: error, description: "as scans.NAME.bad_points"}
      synthetic: {$ref: "#/$defs/synthetic_plot"}
      stations: {type: array, minItems: 2, items: {$ref: "#/$defs/name"}, description: "the plot's scans (names under scans), registered in one plot frame: each with its origin (and yaw_deg) in that frame, or an E57/PTX pose"}
      centre: {type: array, items: {type: number}, minItems: 3, maxItems: 3, default: [0, 0, 0], description: "the plot centre in the plot frame: the evaluation scores trees within evaluation.plot_range_m of it"}
  photoset:
    type: object
    additionalProperties: false
    description: "a photo set: either {synthetic: {...}} or {dir: FOLDER}"
    oneOf:
      - required: [synthetic]
        not: {required: [dir]}
      - required: [dir]
        not: {required: [synthetic]}
    properties:
      synthetic: {$ref: "#/$defs/synthetic_photos"}
      dir: {type: string, description: folder holding images/ and masks/ with matching file stems}

properties:
  scans:
    type: object
    description: "scan name -> source (may be empty when plots has a synthetic plot)"
    propertyNames: {$ref: "#/$defs/name"}
    additionalProperties: {$ref: "#/$defs/scan"}
  plots:
    type: object
    default: {}
    description: "plot name -> its stations (docs/plots.md): each station is processed as a scan, their labels are fused into one plot cloud with one tree list"
    propertyNames: {$ref: "#/$defs/name"}
    additionalProperties: {$ref: "#/$defs/plot"}
  fusion:
    type: object
    additionalProperties: false
    default: {}
    description: "how the stations' labels of a plot are fused into the plot cloud (docs/plots.md)"
    properties:
      voxel_m: {type: number, minimum: 0, default: 0.05, description: "each point takes the mean stem probability of the labelled points of every station within its cube of this size; 0: each point keeps its own station's"}
  photos:
    type: object
    description: photo-set name -> source
    minProperties: 1
    propertyNames: {$ref: "#/$defs/name"}
    additionalProperties: {$ref: "#/$defs/photoset"}
  datasets:
    type: object
    description: training-set name -> photo set and augmentation
    minProperties: 1
    propertyNames: {$ref: "#/$defs/name"}
    additionalProperties:
      type: object
      additionalProperties: false
      required: [photos]
      properties:
        photos: {type: string, description: name of a photo set under photos}
        augment: {type: boolean, default: false, description: "6x augmentation (gamma brightness/saturation 0.6-3.0, horizontal flip)"}
        seed: {type: integer, minimum: 0, default: 0, description: augmentation seed}
  projection:
    type: object
    additionalProperties: false
    default: {}
    properties:
      face_size: {type: integer, minimum: 8, default: 512, description: face image side in pixels}
      faces:
        type: array
        items: {type: string, enum: [px, py, nx, ny, pz, nz]}
        minItems: 1
        uniqueItems: true
        default: [px, py, nx, ny]
        description: faces written (px = +X ... nz = -Z); the default is the paper's four horizontal faces
      yaw_offsets_deg: {type: array, items: {type: number}, minItems: 1, default: [0], description: one cube per yaw offset (views)}
      min_range: {type: number, minimum: 0, default: 0.1, description: points closer than this (m) are flagged invalid}
  model:
    type: object
    additionalProperties: false
    default: {}
    properties:
      encoder: {type: string, default: resnet18, description: segmentation-models-pytorch encoder name (the paper's is vgg16)}
      encoder_weights: {type: ["null", string], default: null, description: "null (from scratch), imagenet, or a path to a local encoder state dict"}
      decoder_channels: {type: array, items: {type: integer, minimum: 1}, minItems: 1, maxItems: 5, default: [256, 128, 64, 32, 16], description: U-Net decoder widths}
      train_size: {type: integer, minimum: 32, multipleOf: 32, default: 224, description: training image size (square)}
      epochs: {type: integer, minimum: 1, default: 4, description: training epochs}
      batch_size: {type: integer, minimum: 1, default: 8, description: training batch size}
      learning_rate: {type: number, exclusiveMinimum: 0, default: 0.001, description: Adam learning rate}
      val_fraction: {type: number, minimum: 0, exclusiveMaximum: 1, default: 0.1, description: share of photos held out for validation}
      seed: {type: integer, minimum: 0, default: 0, description: training seed}
      precision: {type: string, enum: [auto, bfloat16, float32], default: float32, description: "float32: the training steps in float32; bfloat16: the forward pass autocast to bfloat16 (channels-last; weights, gradients and loss float32); auto: bfloat16 where the device computes it natively"}
      scan_augment:
        type: ["null", object]
        default: null
        additionalProperties: false
        description: "scan-like training augmentations (cubeseg/segmentation/augment.py, docs/segmentation.md); null: none. Missing keys take the defaults given in each description (set by cubeseg.segmentation.augment)"
        properties:
          zoom: {type: ["null", array], items: {type: number, exclusiveMinimum: 0, maximum: 1}, minItems: 2, maxItems: 2, description: "default [0.35, 1.0]: crop a random square of [lo, hi] of the image side and resize it to train_size (stems as wide as on faces); null: off"}
          sky: {type: ["null", number], minimum: 0, maximum: 1, description: "default 0.5: probability that the photo's sky becomes the no-return colour (black)"}
          holes: {type: ["null", number], minimum: 0, maximum: 1, description: "default 0.3: probability of random black no-return holes (mask 0 there)"}
          sparse: {type: ["null", number], minimum: 0, maximum: 1, description: "default 0.3: probability of a band of randomly dropped pixels (the sparse far field)"}
          tone: {type: ["null", number], minimum: 0, maximum: 1, description: "default 0.5: probability of a darker, less saturated image with exposure seams (the scanner's camera)"}
          blur: {type: ["null", number], minimum: 0, maximum: 1, description: "default 0.3: probability of a Gaussian blur of 0.5-1.2 px"}
  selftrain:
    type: object
    additionalProperties: false
    default: {}
    description: "self-training on the scans' own faces from the 3D-checked labels (docs/segmentation.md)"
    properties:
      enabled: {type: boolean, default: true, description: "add the self-trained models (TEACHER_self) to every table"}
      teachers: {type: ["null", array], items: {type: string}, default: null, description: "datasets whose models are the teachers; each gives a model TEACHER_self; null: the datasets with augment true (the first dataset when none is)"}
      regime: {type: string, enum: [held_out, transductive, both], default: held_out, description: "held_out: each scan is labelled by a model trained on the other scans' pseudo-labels (needs two scans or more: left out with a warning otherwise); transductive: one model trained on every scan's (model TEACHER_self_td); both: the two"}
      agree_with: {type: ["null", array], items: {type: string}, default: null, description: "datasets whose models' 3D-checked labels must agree with the teacher's: a face pixel is stem where all call it stem, background where none does, ignored where they disagree; null: every dataset but the teacher's; []: the teacher's labels alone"}
      rounds: {type: integer, minimum: 1, default: 1, description: "rounds of self-training; round r > 1 learns from round r-1's labels and is the model TEACHER_self<r>"}
      channels: {type: array, items: {type: string, enum: [rgb, depth, intensity]}, minItems: 1, default: [rgb, depth, intensity], description: "input channels, rgb first: depth is the face pixel's range, intensity the scan's (left out when a scan the model learns from or labels has none)"}
      steps: {type: [integer, array], items: {type: integer, minimum: 1}, minItems: 1, minimum: 1, default: 200, description: "Adam steps; a list gives each round its own (round r takes the r-th, the last one for later rounds)"}
      batch_size: {type: integer, minimum: 2, default: 8, description: crops per step}
      crop: {type: integer, minimum: 32, multipleOf: 32, default: 192, description: side of the random square crops of the faces}
      learning_rate: {type: number, exclusiveMinimum: 0, default: 0.001, description: Adam learning rate}
      border_px: {type: integer, minimum: 0, default: 0, description: pixels on each side of a stem outline that the loss ignores}
      max_range_m: {type: ["null", number], exclusiveMinimum: 0, default: null, description: "pixels whose point is farther from the scanner than this are ignored by the loss (null: none)"}
      tone: {type: boolean, default: true, description: "the training faces get the teacher's tone correction (inference.tone), which the self-trained model's inference then applies too"}
      color_jitter: {type: boolean, default: true, description: "each crop gets a random tone (gamma, white balance, saturation), so the network does not learn one camera's colours"}
      ring_crops: {type: boolean, default: true, description: "a crop may run across the right edge of a horizontal face into its neighbour in the ring (px, ny, nx, py), as inference.context_px shows the faces; false: each crop within one face"}
      ema: {type: ["null", number], minimum: 0, exclusiveMaximum: 1, default: 0.98, description: "the checkpoint keeps the exponential moving average of the weights over the steps, each step weighing 1 - ema (0.98: about the last 50 steps); null: the last step's weights"}
      precision: {type: string, enum: [auto, bfloat16, float32], default: auto, description: "auto: the training steps in bfloat16 (autocast; weights and loss float32) where the processor computes it natively (CUDA, or a CPU with AVX512-BF16 or AMX), else float32; bfloat16 or float32 force one"}
      seed: {type: integer, minimum: 0, default: 0, description: seed of the crops, the jitter and the new weights}
  inference:
    type: object
    additionalProperties: false
    default: {}
    properties:
      size: {type: string, enum: [native, train], default: native, description: run on faces at their native size or resized to model.train_size}
      batch_size: {type: integer, minimum: 1, default: 4, description: faces per inference batch}
      tone: {type: string, enum: [photo, none], default: photo, description: "photo: each face's colour channels are gamma-corrected onto the medians of the photos the network learnt from (the checkpoint's photo_tone), so another camera looks like the photos; none: the faces as they are"}
      flip: {type: boolean, default: false, description: "test-time augmentation: each face is also predicted mirrored left-right and the two probabilities are averaged (twice the time)"}
      context_px: {type: integer, minimum: 0, default: 64, description: "each face of a view's horizontal ring (px, ny, nx, py) is predicted with this many columns of its left and right neighbours beside it and cropped back, so that a stem cut by a face's edge is seen whole; 0: each face alone"}
  reprojection:
    type: object
    additionalProperties: false
    default: {}
    properties:
      mode: {type: string, enum: [pixel, depth], default: depth, description: "pixel: every point of a pixel takes its label (the paper); depth: only points near the pixel's nearest range"}
      depth_tolerance: {type: number, exclusiveMinimum: 0, default: 0.05, description: relative range tolerance of depth mode}
      threshold: {type: number, minimum: 0, maximum: 1, default: 0.5, description: stem probability threshold}
      neighbours: {type: integer, minimum: 1, default: 8, description: 3D neighbours that label hidden points in depth mode}
      engine: {type: string, enum: [auto, laspy, pdal], default: auto, description: "writer of the labelled LAZ: laspy (bit-identical copy), pdal (needs the pdal Python package), auto = laspy"}
      las_classes:
        type: object
        additionalProperties: false
        default: {}
        description: "LAS classes in the labelled LAZ (and 3DFin's): ground 2, stems stem (or stem_legacy), others 1; the scan's classification kept in source_classification"
        properties:
          enabled: {type: boolean, default: true, description: "write the classes; false leaves classification as in the scan"}
          stem: {type: integer, minimum: 0, maximum: 255, not: {enum: [1, 2]}, default: 64, description: "stem class in point formats 6-10 (64: the first user-definable class of LAS 1.4)"}
          stem_legacy: {type: integer, minimum: 0, maximum: 31, not: {enum: [1, 2]}, default: 5, description: "stem class in point formats 0-5, whose 5-bit classification has no user-definable class (5: ASPRS high vegetation)"}
  ground:
    type: object
    additionalProperties: false
    default: {}
    properties:
      method: {type: string, enum: [csf, class2, none], default: csf, description: "csf: cloth simulation filter; class2: the scan's own LAS class 2; none: no ground"}
      cloth_resolution_m: {type: number, exclusiveMinimum: 0, default: 0.5, description: CSF cloth grid size}
      class_threshold_m: {type: number, exclusiveMinimum: 0, default: 0.3, description: points closer than this to the settled cloth are ground (CSF)}
      rigidness: {type: integer, enum: [1, 2, 3], default: 2, description: "CSF cloth rigidness: 1 steep slopes, 2 relief, 3 flat"}
      slope_smooth: {type: boolean, default: true, description: CSF post-processing of steep slopes}
      iterations: {type: integer, minimum: 1, default: 500, description: CSF simulation steps}
      cell_m: {type: number, exclusiveMinimum: 0, default: 0.5, description: cell size of the terrain model that gives each point's height above ground}
      forbid_stem: {type: boolean, default: true, description: ground points are never labelled stem (after reprojection)}
      mask_faces: {type: boolean, default: false, description: ground pixels of the faces are set to black (no return) before inference}
  refinement:
    type: object
    additionalProperties: false
    default: {}
    properties:
      enabled: {type: boolean, default: true, description: "check every stem instance in 3D after reprojection (docs/refinement.md); false keeps every cluster of stem points"}
      cluster_distance_m: {type: number, exclusiveMinimum: 0, default: 0.3, description: linking distance of stem points into instances}
      min_points: {type: integer, minimum: 1, default: 10, description: smaller clusters lose their stem label}
      min_height_m: {type: number, minimum: 0, default: 1.0, description: an instance must span at least this vertically}
      max_tilt_deg: {type: number, exclusiveMinimum: 0, maximum: 90, default: 30.0, description: largest angle of an instance's principal axis from vertical}
      min_elongation: {type: number, minimum: 1, default: 2.0, description: "smallest sqrt(l1 / l2) of the instance's two largest covariance eigenvalues"}
      max_base_height_m: {type: ["null", number], minimum: 0, default: 4.0, description: "an instance's lowest point must be at most this far above the ground (null: no test; skipped without a ground rule)"}
      join_distance_m: {type: ["null", number], exclusiveMinimum: 0, default: 0.5, description: "pieces of one stem are joined when each one's centroid lies within this horizontal distance of the other's axis (null: no joining)"}
      band_m: {type: ["null", number], exclusiveMinimum: 0, default: 3.0, description: "stem points are cut into bands of this height above ground before the pieces are tested (null: whole clusters)"}
      occluded_base: {type: boolean, default: true, description: "a stem seen only from above max_base_height_m is kept when at least occluded_share of the line of sight to its axis below is hidden by nearer points"}
      occluded_share: {type: number, minimum: 0, maximum: 1, default: 0.7, description: "share of the samples below such a stem that must be hidden"}
      open_top_share: {type: ["null", number], exclusiveMinimum: 0, maximum: 1, default: 0.5, description: "a stem is rejected when at least this share of its axis in the 2 m above its top was seen through (a pole or post ends in free space; null: no test)"}
      follow_top: {type: boolean, default: true, description: "the open-top test follows a kept stem's column up through the unlabelled points above its labels and, where it stands free and ends there (a pole beside the scanner whose top is above the faces' 45 degrees), looks just above that end"}
      join_short: {type: boolean, default: true, description: "pieces shorter than min_height_m that pass the tilt and elongation tests are joined too, and pass the height test when their joined stem spans min_height_m (false: rejected before the joining)"}
      complete: {type: boolean, default: true, description: "label the points inside each kept stem's cylinders that the network missed"}
      radius_tolerance_m: {type: number, minimum: 0, default: 0.15, description: "completion: a point joins a stem piece within its radius plus this"}
      extend_m: {type: number, minimum: 0, default: 6.0, description: "completion: each stem piece's cylinder reaches this far below and above its points"}
      foot_min_height_m: {type: ["null", number], default: 0.0, description: "completion: ground points at least this high above the ground join a kept stem's cylinder (the ground filter's threshold takes every stem's foot); null: ground points never join"}
  evaluation:
    type: object
    additionalProperties: false
    default: {}
    properties:
      detection_range_m: {type: number, exclusiveMinimum: 0, default: 15.0, description: horizontal range of the evaluated trees}
      plot_range_m: {type: number, exclusiveMinimum: 0, default: 20.0, description: "plots of several stations: horizontal range from the plot centre of the evaluated trees"}
      cluster_distance_m: {type: number, exclusiveMinimum: 0, default: 0.3, description: linking distance of stem points into predicted trees}
      min_cluster_points: {type: integer, minimum: 1, default: 10, description: smaller predicted clusters are ignored}
      min_instance_height_m: {type: number, minimum: 0, default: 1.0, description: "predicted instances spanning less than this vertically (m) are not trees (0 keeps all)"}
      partial_fraction: {type: number, minimum: 0, maximum: 1, default: 0.6, description: a TP with less than this share of its stem points labelled is partial}
      fp_range_m: {type: ["null", number], exclusiveMinimum: 0, default: null, description: "only predicted instances whose base (mean x, y of their lowest 0.5 m) lies within this horizontal range can be false positives; null: the detection range. The paper's rule (every instance, trees beyond the detection range included) is always in the paper_fp, paper_precision and paper_f1 columns"}
      color_baseline: {type: boolean, default: true, description: also evaluate a colour-only per-pixel classifier trained on the first dataset's photo set}
      color_baseline_bins: {type: integer, minimum: 1, maximum: 256, default: 32, description: "the colour baseline's histogram levels per RGB channel (32: 32768 colour bins)"}
  peers:
    type: object
    additionalProperties: false
    default: {}
    description: other stem-segmentation methods run on the same scans and scored in the same tables (docs/threedfin.md)
    properties:
      threedfin:
        type: object
        additionalProperties: false
        default: {}
        description: "3DFin (dendromatics 0.7.0, 3DFin 0.6.0's default parameters), run in its own environment; rows 3dfin in results/metrics.csv"
        properties:
          enabled: {type: boolean, default: false, description: "run 3DFin on every scan (results/labeled/3dfin/{scan}.laz, results/inventory/3dfin/{scan}.csv) and evaluate it"}
          python: {type: string, minLength: 1, default: .venv-3dfin/bin/python, description: "interpreter of the environment holding dendromatics (make env-3dfin); a relative path is relative to the folder of the Snakefile"}
  inventory:
    type: object
    additionalProperties: false
    default: {}
    description: "tree inventory per (model, scan): stem positions and DBH (docs/inventory.md)"
    properties:
      method: {type: string, enum: [cylinder, circle], default: cylinder, description: "cylinder: a tapered, leaning cylinder fitted to the stem within cylinder_half_height_m of breast height; circle: the breast-height slice's circle alone"}
      breast_height_m: {type: number, exclusiveMinimum: 0, default: 1.3, description: height above the ground of the DBH}
      slice_half_width_m: {type: number, exclusiveMinimum: 0, default: 0.1, description: "half the height of each slice fitted by a circle (breast height and check_heights_m)"}
      max_slice_half_width_m: {type: number, exclusiveMinimum: 0, default: 0.25, description: a slice with fewer than min_points is widened up to this half height}
      check_heights_m: {type: array, items: {type: number, exclusiveMinimum: 0}, default: [1.0, 1.6], description: "slices above and below breast height whose circles must not contradict the DBH"}
      cylinder_half_height_m: {type: number, exclusiveMinimum: 0, default: 0.6, description: "cylinder method: the stem's points within this height of breast height are fitted together"}
      min_points: {type: integer, minimum: 6, default: 15, description: fewest points (inliers) a fit may use}
      inlier_threshold_m: {type: number, exclusiveMinimum: 0, default: 0.015, description: "points within this distance of the circle or cylinder are inliers (about 3x the range noise); the rest (branches, foliage, other objects) are ignored"}
      min_inlier_fraction: {type: number, minimum: 0, maximum: 1, default: 0.5, description: fewest inliers as a share of the fitted points}
      max_residual_m: {type: number, exclusiveMinimum: 0, default: 0.01, description: largest RMS residual of the inliers}
      min_arc_deg: {type: number, minimum: 0, maximum: 360, default: 60.0, description: "least arc of the circumference the inliers cover (one station sees at most about 180 deg)"}
      max_dbh_se_m: {type: number, exclusiveMinimum: 0, default: 0.01, description: largest standard error of the DBH from the fit's covariance}
      dbh_range_m: {type: array, items: {type: number, minimum: 0}, minItems: 2, maxItems: 2, default: [0.05, 1.5], description: plausible DBH range}
      max_taper: {type: number, minimum: 0, default: 0.1, description: "cylinder method: largest change of the radius per metre of height"}
      max_slice_difference: {type: number, minimum: 0, default: 0.1, description: "a passing check slice contradicts the DBH when their diameters differ by more than this share of the larger"}
      local_ground: {type: boolean, default: true, description: "each stem's ground from a plane through the ground points around its foot (else the ground rule's terrain model)"}
      ransac_iterations: {type: integer, minimum: 1, default: 300, description: three-point circle draws per slice}
      match_distance_m: {type: number, exclusiveMinimum: 0, default: 0.5, description: "scoring: an inventory tree matches a true tree when their bases are at most this far apart horizontally"}
