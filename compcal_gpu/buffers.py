"""Reused memory for the GPU codec paths: named device scratch buffers that grow as needed, and a
pool of host blocks (pinned on CUDA) lent out until their last user gives them back.
"""
from __future__ import annotations

import threading

import numpy as np

__all__ = ["DeviceBuffers", "HostBlock", "HostPool", "host_pool"]


class DeviceBuffers:
    """Named 1-D scratch buffers on one device, reused between batches and grown when a batch
    needs more (other sizes share them). Not thread-safe: one per worker object."""

    def __init__(self, wp, device):
        self.wp, self.device = wp, device
        self._buffers = {}

    def get(self, name, shape, dtype):
        """A ``shape`` view of buffer ``name`` of Warp ``dtype`` (its contents undefined)."""
        size = int(np.prod(shape))
        b = self._buffers.get(name)
        if b is None or b.dtype != dtype or b.size < size:
            b = self._buffers[name] = self.wp.empty(max(size, 1), dtype=dtype, device=self.device)
        return self.wp.array(ptr=b.ptr, dtype=dtype, shape=tuple(shape), device=self.device)

    def upload(self, name, values, dtype, stream=None):
        """A device copy of the numpy array ``values`` in buffer ``name``, made on ``stream`` (a
        Warp stream of the device; None: the device's current stream). Workers in threads of
        their own pass their stream: a device's current stream is one for every thread."""
        values = np.ascontiguousarray(values)
        dst = self.get(name, values.shape, dtype)
        self.wp.copy(dst, self.wp.array(values, dtype=dtype, device="cpu"), stream=stream)
        return dst

    def download(self, array, stream=None):
        """A numpy copy of the device ``array``, copied on ``stream`` (None: the device's current
        stream) and waited for."""
        if not array.device.is_cuda:
            return array.numpy().copy()
        host = self.wp.empty(array.shape, dtype=array.dtype, device="cpu")
        self.wp.copy(host, array, stream=stream)
        self.wp.synchronize_stream(stream if stream is not None else self.wp.get_stream(array.device))
        return host.numpy()


class HostBlock:
    """A lent host block: ``array`` (a Warp uint8 array on the CPU, pinned where the pool pins)
    and ``view`` (numpy, the first ``nbytes`` bytes). :meth:`release` once per user given to
    :meth:`HostPool.take`; the last one returns it to the pool."""

    def __init__(self, pool, array, nbytes, users):
        self.pool, self.array, self.users = pool, array, int(users)
        self.view = array.numpy()[:nbytes]

    def release(self):
        with self.pool.lock:
            self.users -= 1
            last = self.users == 0
        if last:
            self.pool.give(self.array)


class HostPool:
    """Host byte blocks for uploads and downloads: pinned (``pinned``) so that copies run at full
    PCIe speed without a staging copy, kept for reuse after their users release them.

    Args:
        pinned: page-locked blocks (CUDA hosts); plain ones otherwise.
        keep_bytes: the most bytes of free blocks kept for reuse (the rest are freed).
    """

    def __init__(self, pinned: bool, keep_bytes: int = 4 << 30):
        self.pinned, self.keep_bytes = bool(pinned), int(keep_bytes)
        self.lock = threading.Lock()
        self._free = []  # Warp arrays, by size

    def take(self, nbytes: int, users: int = 1) -> HostBlock:
        """A block of at least ``nbytes`` bytes for ``users`` releases."""
        import warp as wp

        nbytes = max(int(nbytes), 1)
        with self.lock:
            for k, a in enumerate(self._free):
                if nbytes <= a.size <= 2 * nbytes + (1 << 20):
                    return HostBlock(self, self._free.pop(k), nbytes, users)
        size = -(-nbytes // (1 << 16)) << 16  # 64 KiB granules, so that near sizes share blocks
        return HostBlock(self, wp.empty(size, dtype=wp.uint8, device="cpu", pinned=self.pinned), nbytes, users)

    def give(self, array):
        with self.lock:
            self._free.append(array)
            self._free.sort(key=lambda a: a.size)
            while sum(a.size for a in self._free) > self.keep_bytes:
                self._free.pop()


_pools = {}
_pools_lock = threading.Lock()


def host_pool(pinned: bool) -> HostPool:
    """The process-wide :class:`HostPool` (pinned or not)."""
    with _pools_lock:
        if pinned not in _pools:
            _pools[pinned] = HostPool(pinned)
        return _pools[pinned]
