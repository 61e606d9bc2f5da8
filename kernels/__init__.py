"""Warp kernels of compcal-gpu, installed as ``compcal_gpu.kernels``.

The correction kernels (forward compound map per output pixel, area-weighted sampling for whole
batches) are the subject of issue 4 and are not written yet; this package holds them once they are.
"""
