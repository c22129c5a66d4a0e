"""2D segmentation: training sets, the U-Net, training, inference, the colour baseline."""
