"""The backbone: voxelization (voxelize), CPU-correct sparse convolution (conv) with its index
pairs on the GPU (pairs_torch) and site keys (sites), the sparse U-Net (unet), height
compression to BEV (compress), assembled in backbone."""
