"""Host-fed streaming: frames start and end in host memory, and upload, kernel and download of
successive batches overlap on three CUDA streams through pinned staging buffers.

On the CPU device there is nothing to overlap: batches are corrected in turn.
"""
from __future__ import annotations

import numpy as np

from .correct import Corrector, _wp

__all__ = ["HostPipeline", "Stager"]


class _Slot:
    """One set of staging buffers: device input and output arrays and their host twins (pinned on
    CUDA, plain on the CPU device)."""

    def __init__(self, in_shape, out_shape, wp_dtype, device):
        wp = _wp()
        pinned = bool(device.is_cuda)
        self.dev_in = wp.empty(in_shape, dtype=wp_dtype, device=device)
        self.dev_out = wp.empty(out_shape, dtype=wp_dtype, device=device)
        self.host_in = wp.empty(in_shape, dtype=wp_dtype, device="cpu", pinned=pinned)
        self.host_out = wp.empty(out_shape, dtype=wp_dtype, device="cpu", pinned=pinned)
        self.view_in = self.host_in.numpy()

    def fill(self, batch):
        """Put ``batch`` into the host input buffer: an array of its shape and dtype, a list of its
        frames (stacked straight into the buffer), or a callable that fills the buffer (given as a
        numpy array of the input shape)."""
        view = self.view_in
        if callable(batch):
            batch(view)
        elif isinstance(batch, np.ndarray):
            if batch.shape != view.shape or batch.dtype != view.dtype:
                raise ValueError(f"batch must be {view.shape} {view.dtype}, got {batch.shape} {batch.dtype}")
            np.copyto(view, batch)
        else:
            np.stack(batch, out=view)


class Stager:
    """One batch at a time host -> device -> host through pinned buffers on a stream of its own
    (for pipelines whose worker threads each own one: their copies and kernels then overlap).

    Args:
        launch: ``launch(src, dst, stream=...)`` of a prepared corrector.
        in_shape, out_shape: the batch shapes; ``wp_dtype``: their Warp dtype; ``device``: the
            Warp device (on the CPU device the same steps run with plain buffers and no stream,
            which is how CI tests them).
    """

    def __init__(self, launch, in_shape, out_shape, wp_dtype, device):
        wp = _wp()
        self.launch = launch
        self.stream = wp.Stream(device) if device.is_cuda else None
        self.slot = _Slot(in_shape, out_shape, wp_dtype, device)

    def __call__(self, batch, drain=None):
        """Correct ``batch`` (anything :meth:`_Slot.fill` takes); returns a new numpy array, or
        ``drain(view)`` of the host output buffer (a numpy view, valid only during the call) when
        ``drain`` is given, for callers that copy the result straight into their own buffers."""
        wp = _wp()
        b = self.slot
        b.fill(batch)
        wp.copy(b.dev_in, b.host_in, stream=self.stream)
        self.launch(b.dev_in, b.dev_out, stream=self.stream)
        wp.copy(b.host_out, b.dev_out, stream=self.stream)
        if self.stream is not None:
            wp.synchronize_stream(self.stream)
        view = b.host_out.numpy()
        return view.copy() if drain is None else drain(view)


class HostPipeline:
    """Overlapped host -> device -> host correction of same-shaped batches.

    Args:
        corrector: a prepared :class:`~compcal_gpu.correct.Corrector` (its input shape and dtype).
        depth: batches in flight (staging slots); 3 lets upload, kernel and download of three
            successive batches run at once.

    Use :meth:`pinned_input` for host buffers that upload without an extra copy, then
    :meth:`run` over an iterable of batches; each yielded output is a view of a pinned buffer that
    stays valid until the next one is taken (pass ``copy=True`` to keep copies).
    """

    def __init__(self, corrector: Corrector, depth: int = 3):
        wp = _wp()
        if depth < 1:
            raise ValueError(f"depth must be at least 1, got {depth}")
        self.corr = corrector
        self.device = corrector.device
        self.depth = depth
        self.cuda = bool(self.device.is_cuda)
        if self.cuda:
            self.slots = [_Slot(corrector.input_shape, corrector.output_shape, corrector.wp_dtype, self.device)
                          for _ in range(depth)]
            self.s_up, self.s_k, self.s_down = (wp.Stream(self.device) for _ in range(3))
            self.done = [None] * depth

    def pinned_input(self):
        """A pinned host array (numpy view) of the input shape, for producers that fill it in place."""
        wp = _wp()
        return wp.empty(self.corr.input_shape, dtype=self.corr.wp_dtype, device="cpu", pinned=True).numpy()

    def _submit(self, slot, batch):
        wp = _wp()
        b = self.slots[slot]
        src = batch  # a pinned Warp array uploads as it is
        if isinstance(batch, np.ndarray):
            b.fill(batch)
            src = b.host_in
        wp.copy(b.dev_in, src, stream=self.s_up)
        up = self.s_up.record_event()
        self.s_k.wait_event(up)
        self.corr.launch(b.dev_in, b.dev_out, stream=self.s_k)
        k = self.s_k.record_event()
        self.s_down.wait_event(k)
        wp.copy(b.host_out, b.dev_out, stream=self.s_down)
        self.done[slot] = self.s_down.record_event()

    def _collect(self, slot, copy):
        wp = _wp()
        wp.synchronize_event(self.done[slot])
        self.done[slot] = None
        out = self.slots[slot].host_out.numpy()
        return out.copy() if copy else out

    def run(self, batches, copy: bool = False):
        """Yield the corrected batch for each input batch (numpy (N, H, W, C) or pinned Warp arrays),
        in order."""
        if not self.cuda:
            for b in batches:
                yield self.corr(np.asarray(b))
            return
        pending = []
        for i, batch in enumerate(batches):
            slot = i % self.depth
            if self.done[slot] is not None:
                yield self._collect(pending.pop(0), copy)
            self._submit(slot, batch)
            pending.append(slot)
        while pending:
            yield self._collect(pending.pop(0), copy)
