# cubeseg embedded default: two synthetic forest plots, a synthetic photo set,
# the paper's two training sets, CPU-sized model settings (see config/paper.yaml
# for the paper's own). Every key is described in config/README.md.

scans:
  plot1:
    synthetic: {seed: 1, angular_step_deg: 0.1}
  plot2:
    synthetic: {seed: 2, angular_step_deg: 0.1}

photos:
  conifers:
    synthetic: {seed: 1000, count: 150}

datasets:
  dataset1: {photos: conifers, augment: false}
  dataset2: {photos: conifers, augment: true}

projection:
  face_size: 512
  faces: [px, py, nx, ny]
  yaw_offsets_deg: [0]
  min_range: 0.1

model:
  # CPU-sized: about 5 minutes for both training sets on 2 cores (docs/segmentation.md);
  # the paper's VGG16 at 224x224 is in config/paper.yaml.
  encoder: resnet18
  encoder_weights: null
  decoder_channels: [128, 64, 32, 16, 8]
  train_size: 128
  epochs: 4
  batch_size: 8
  learning_rate: 0.001
  val_fraction: 0.1
  seed: 0

selftrain:
  # The photo-trained teacher's 3D-checked labels of the scans, drawn onto their faces,
  # fine-tune it into dataset2_self (docs/segmentation.md): each scan is labelled by a model
  # trained on the other scans' pseudo-labels (held out); range and, where the
  # scans have it, intensity beside RGB.
  enabled: true
  teachers: [dataset2]
  # the other photo networks' 3D-checked labels must agree with the teacher's (null: every
  # dataset but the teacher's, here dataset1); a pixel where they disagree is ignored
  agree_with: null
  regime: held_out
  rounds: 1
  channels: [rgb, depth, intensity]
  steps: 200
  batch_size: 8
  crop: 192
  learning_rate: 0.001
  border_px: 0
  color_jitter: true
  precision: auto  # bfloat16 training where the CPU has it natively
  ring_crops: true  # crops may run on into the ring's next face, as inference sees them
  ema: 0.98  # the checkpoint: the moving average of the weights over about 50 steps
  seed: 0

inference:
  size: native
  batch_size: 4
  # each face's colours gamma-corrected onto the photos' medians (docs/segmentation.md)
  tone: photo
  # each horizontal face predicted with 64 columns of its ring neighbours on either side
  context_px: 64

reprojection:
  mode: depth
  depth_tolerance: 0.05
  threshold: 0.5
  neighbours: 8
  # LAS classes in the labelled LAZ for GIS tools' class filters: ground 2, stems 64
  # (point formats 6-10; 5 in formats 0-5), others 1; the scan's own classification is kept
  # in the extra dimension source_classification (docs/reprojection.md).
  las_classes: {enabled: true, stem: 64, stem_legacy: 5}

evaluation:
  detection_range_m: 15.0
  cluster_distance_m: 0.3
  min_cluster_points: 10
  partial_fraction: 0.6

peers:
  # 3DFin beside the networks, with its default parameters (docs/threedfin.md): its own
  # environment, made by `make env-3dfin` (`make run` makes it).
  threedfin: {enabled: true}
