"""The GevBEV network by concept.

sparse/   voxelization, CPU-correct sparse convolution, the sparse U-Net, height compression
          (the backbone: sparse/backbone.py)
heads/    detection (anchors, decode, NMS, late fusion), the evidential distribution heads
          and their fields, training targets, stage-two keypoints and the RoI head
gevbev.py the assembled model (variants), config.py and networks.py its configurations,
runtime.py Perception (inference for nodes and eval), checkpoint.py checkpoint I/O: inference
imports these without the training code (gevbev_core/train).
"""
