# Tiny configuration for the tests and CI: one coarse synthetic plot, a few small photos,
# a tiny network trained for a few epochs. Run with
#   snakemake -c2 --configfile config/test.yaml --replace-workflow-config results/metrics.csv

scans:
  tiny:
    synthetic: {seed: 7, angular_step_deg: 0.5, plot_radius_m: 25.0}

photos:
  tinyphotos:
    synthetic: {seed: 500, count: 32, width: 160, height: 120}

datasets:
  dataset1: {photos: tinyphotos, augment: false}
  dataset2: {photos: tinyphotos, augment: true}

projection:
  face_size: 128
  faces: [px, py, nx, ny]
  yaw_offsets_deg: [0]

model:
  encoder: resnet18
  encoder_weights: null
  decoder_channels: [64, 32, 16, 16, 8]
  train_size: 96
  epochs: 16
  batch_size: 8
  learning_rate: 0.002

selftrain:
  # one scan: the held-out regime needs two
  regime: transductive
  steps: 6
  batch_size: 4
  crop: 64

inference:
  size: native
