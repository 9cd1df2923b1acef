"""The backbone: voxelization (voxelize), CPU-correct sparse convolution (conv), the sparse
U-Net (unet), height compression to BEV (compress), assembled in backbone."""
