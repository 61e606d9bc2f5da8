"""Warp kernels of compcal-gpu, installed as ``compcal_gpu.kernels``.

``remap``: the general correction kernel (forward compound map per output pixel, bilinear area
weights or Catmull-Rom bicubic, constant / replicate / reflect borders, uint8 / uint16 / float32 /
float16, 1-4 channels, batches with coefficients per batch or per frame). ``strip_u8``: the uint8
bilinear fast path (several pixels a thread, fixed-point positions). The package reaches them
through :func:`compcal_gpu._kernels.kernels_module`.
"""
