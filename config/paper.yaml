# The paper's settings (Mizoguchi 2026): 0.04-degree scans (~20 M points each), 512x512
# faces, a U-Net with an ImageNet-pretrained VGG16 encoder trained at 224x224, and the
# paper's per-pixel reprojection. Pretrained weights must be supplied offline (see
# docs/segmentation.md). Run with
#   snakemake -c2 --configfile config/paper.yaml --replace-workflow-config results/metrics.csv

scans:
  plot1:
    synthetic: {seed: 1, angular_step_deg: 0.04}
  plot2:
    synthetic: {seed: 2, angular_step_deg: 0.04}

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

model:
  encoder: vgg16
  encoder_weights: imagenet
  train_size: 224
  epochs: 30
  batch_size: 8
  learning_rate: 0.0001

inference:
  size: train

reprojection:
  mode: pixel
  threshold: 0.5
