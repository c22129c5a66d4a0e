# Validation config: the default config with synthetic plots of other seeds (101-104),
# which the default plots (seeds 1, 2) are not. Settings are chosen on these (and on
# seeds 105 and 106 for the line-of-sight tests, docs/refinement.md), and the default
# plots are reported apart. Run with
#   snakemake -c2 --configfile=config/validation.yaml --replace-workflow-config results/metrics.csv

scans:
  val101:
    synthetic: {seed: 101, angular_step_deg: 0.1}
  val102:
    synthetic: {seed: 102, angular_step_deg: 0.1}
  val103:
    synthetic: {seed: 103, angular_step_deg: 0.1}
  val104:
    synthetic: {seed: 104, angular_step_deg: 0.1}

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

inference:
  size: native
  batch_size: 4

reprojection:
  mode: depth
  depth_tolerance: 0.05
  threshold: 0.5
  neighbours: 8

evaluation:
  detection_range_m: 15.0
  cluster_distance_m: 0.3
  min_cluster_points: 10
  partial_fraction: 0.6

peers:
  threedfin: {enabled: true}
