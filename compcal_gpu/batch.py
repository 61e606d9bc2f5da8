"""Correct folders of image files: plan (mirror the input tree, safety checks), then decode and
encode in worker threads around GPU batches grouped by image shape.

Safety rules: inputs are never modified; nothing is written inside an input folder unless
``inside_ok``; every output is written under a temporary name and renamed, so a crash or
``kill -9`` leaves no partial file under a final name; existing outputs are kept unless
``overwrite`` (or skipped when up to date with ``resume``); a bad file is reported and the batch
goes on.
"""
from __future__ import annotations

import collections
import json
import os
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass, field

import numpy as np

from ._io import atomic_write_bytes, check_output_folder, is_partial_of
from .gpu_jpeg import (ENCODERS, JPEG_EXTENSIONS, HostShare, available, codecs_set_up, encode_on_host, give_codec,
                       take_codec)
from .gpu_tiff import TiffItem, give_tiff_codec, read_tiff, take_tiff_codec
from .jpeg_markers import JpegStream, read_header, with_segments, without_exif_thumbnail
from .calibration import Calibration
from .images import ImageError, check_png_level, image_extensions, read_image, write_image
from .multi import CorrectorCache, DevicePool, fast_switching, resolve_devices
from .progress import Progress
from .tiff_file import TIFF_EXTENSIONS, NotForGpu, exif_entries

__all__ = ["Job", "PlanError", "BatchOptions", "BatchSummary", "plan_jobs", "correct_files", "stale_partials"]


class PlanError(ValueError):
    """The job cannot start (bad inputs, unsafe output folder, existing outputs)."""


@dataclass
class Job:
    src: str
    dst: str
    action: str = "correct"  # "correct" or "skip" (resume: output up to date)


#: The sizes of the first batches on the GPU codec paths: small, so that the GPU and then the write
#: threads start sooner (a full first batch of 32 1080p JPEGs keeps them idle for its whole
#: decode, correction and encode); the later ones are ``jpeg_batch`` / ``tiff_batch``.
START_BATCHES = (8, 16)

#: ``BatchOptions.codecs``: where JPEG inputs with JPEG outputs, and TIFF inputs with TIFF outputs,
#: are decoded and encoded: "auto" on the GPU where the devices are CUDA (JPEG: and nvImageCodec
#: is installed, and :func:`jpeg_on_gpu` finds enough of them), "gpu" on the devices whatever
#: they are (how the CPU device tests these paths), "cpu" by OpenImageIO on the host's cores.
CODECS = ("auto", "gpu", "cpu")
#: The fewest JPEG -> JPEG files for which ``codecs="auto"`` takes the GPU JPEG path in a process
#: that has not set it up yet. Setting it up (nvImageCodec's import and its first decode, about
#: 1.7-2 s on an H100 host) costs more than it wins on small folders: whole `compcal correct`
#: commands on 1080p JPEGs (session 22, bench/h100_s22_run11_pipeline_jpeg_cli_*.log), GPU codecs
#: against host codecs: 100 files 4.89-4.90 s against 2.80-2.83 s, 500 files 5.60-5.64 against
#: 4.02-4.13, 1,500 files 7.44-7.73 against 7.26-7.48; the rates after the start (about 555 and
#: 333 files/s) put the crossing near 1,750 files.
GPU_JPEG_MIN_FILES = 2000
#: Host read and write threads each (``jobs=0``) when every file takes the GPU codec path, by
#: encoder (H100, session 7: 8 + 8 beat 4 + 4 with the Warp encoder, 1,058 against 930-940
#: files/s; with nvImageCodec's 4 + 4 beat 16 + 16, which compete with its calls for the GIL).
GPU_JPEG_THREADS = {"warp": 8, "nvimgcodec": 4}
#: ``BatchOptions.jpeg_encoder``: "auto" is the Warp encoder on CUDA devices, nvImageCodec's
#: (CPU) encoder on the CPU device (where the Warp kernels run one core).
JPEG_ENCODERS = ("auto",) + ENCODERS


@dataclass
class BatchOptions:
    """Options of :func:`correct_files` (see ``compcal correct --help``)."""

    batch: int = 8
    jobs: int = 0  # decode / encode threads each; 0: the host's cores (GPU_JPEG_THREADS for GPU-codec JPEGs)
    device: object = None  # a device, a list, "a,b" or "all" (see compcal_gpu.multi)
    interp: str = "bilinear"
    border: str = "constant"
    fill: float = 0.0
    what: str = "all"
    mode: str = "same"
    quality: int = 95
    png_level: int = 1  # PNG outputs' zlib level 0..9 (images.write_image)
    metadata: bool = True
    codecs: str = "auto"  # JPEG -> JPEG codecs: "auto" (GPU when nvImageCodec and CUDA), "gpu", "cpu"
    gpu_workers: int = 2  # worker threads a CUDA device (each with its own stream and staging)
    jpeg_batch: int = 32  # JPEGs per batch on the GPU codec path (H100, session 7: 32 beat 16 and 64)
    tiff_batch: int = 32  # TIFFs per batch on the GPU codec path (a thread a strip: batches fill the GPU)
    sync: bool = True  # flush each output to the disk before its rename (compcal_gpu._io)
    host_encode: bool = False  # GPU codec path: the host's write threads encode part of each batch
    jpeg_encoder: str = "auto"  # GPU codec path's encoder: JPEG_ENCODERS ("warp": compcal_gpu.jpeg_encode)
    start_batches: tuple = START_BATCHES  # GPU codec paths: the first batches' sizes (then jpeg_batch / tiff_batch)
    memory: int | None = None  # bytes of images in flight at most (about); None: memory_budget()
    procs: int = 0  # worker processes (compcal_gpu.procs); 0: auto (PROCS_GPU_JPEG for GPU-path JPEG folders)

    def __post_init__(self):
        if self.codecs not in CODECS:
            raise ValueError(f"codecs must be one of {', '.join(CODECS)}, got {self.codecs!r}")
        if self.jpeg_encoder not in JPEG_ENCODERS:
            raise ValueError(f"jpeg_encoder must be one of {', '.join(JPEG_ENCODERS)}, got {self.jpeg_encoder!r}")
        if int(self.jpeg_batch) < 1:
            raise ValueError(f"jpeg_batch must be at least 1, got {self.jpeg_batch!r}")
        if int(self.tiff_batch) < 1:
            raise ValueError(f"tiff_batch must be at least 1, got {self.tiff_batch!r}")
        if int(self.gpu_workers) < 1:
            raise ValueError(f"gpu_workers must be at least 1, got {self.gpu_workers!r}")
        if int(self.batch) < 1:
            raise ValueError(f"batch must be at least 1, got {self.batch!r}")
        if int(self.jobs) < 0:
            raise ValueError(f"jobs must be 0 (all cores) or more, got {self.jobs!r}")
        if not 1 <= int(self.quality) <= 100:
            raise ValueError(f"quality must be 1..100, got {self.quality!r}")
        check_png_level(self.png_level)
        if self.memory is not None and not int(self.memory) >= 1:
            raise ValueError(f"memory must be a positive number of bytes, got {self.memory!r}")
        if isinstance(self.procs, bool) or not isinstance(self.procs, int) or self.procs < 0:
            raise ValueError(f"procs must be 0 (auto) or a number of processes, got {self.procs!r}")
        if any(int(n) < 1 for n in self.start_batches):
            raise ValueError(f"start_batches must be sizes of at least 1, got {self.start_batches!r}")
        # the correction's own options, checked here once rather than failing every file
        from .correct import check_options

        check_options(interp=self.interp, border=self.border, what=self.what, mode=self.mode, fill=self.fill)


@dataclass
class BatchSummary:
    """What a batch run did; ``to_json`` for ``--summary``."""

    total: int = 0
    done: int = 0
    skipped: int = 0
    failed: list = field(default_factory=list)  # [{"file": ..., "error": ...}]
    wall_s: float = 0.0
    decode_s: float = 0.0  # summed over worker threads
    kernel_s: float = 0.0  # GPU batches, submission to result (upload and download included)
    encode_s: float = 0.0  # summed over worker threads
    device: str = ""
    host_encoded: int = 0  # GPU codec path: JPEGs encoded by the host's threads instead of the GPU

    @property
    def files_per_s(self) -> float:
        return self.done / self.wall_s if self.wall_s > 0 else 0.0

    def to_json(self) -> str:
        d = asdict(self)
        d["files_per_s"] = self.files_per_s
        return json.dumps(d, indent=2)


def walk_images(folder, exclude=()):
    """(image files under ``folder``, recursively and sorted, hidden ones and folders in
    ``exclude`` (real paths) skipped; the number of other files)."""
    exts = image_extensions()
    found, ignored = [], 0
    for root, dirs, files in os.walk(folder):
        dirs[:] = sorted(d for d in dirs if not d.startswith(".")
                         and os.path.realpath(os.path.join(root, d)) not in exclude)
        for name in sorted(files):
            if name.startswith("."):  # hidden files, our temporary files among them
                continue
            if os.path.splitext(name)[1].lower() in exts:
                found.append(os.path.join(root, name))
            else:
                ignored += 1
    return found, ignored


def _inside(path, folder) -> bool:
    path, folder = os.path.realpath(path), os.path.realpath(folder)
    return path == folder or path.startswith(folder.rstrip(os.sep) + os.sep)


def plan_jobs(inputs, outdir, calibration_path=None, overwrite=False, resume=False, inside_ok=False):
    """Map input files and folders (recursive) to outputs mirroring the tree under ``outdir``.

    A folder's files keep their paths relative to the folder; a file given by name goes to
    ``outdir/<name>``. Returns ``(jobs, ignored)`` where ``ignored`` counts files in the folders
    that are not images by extension.

    Raises:
        PlanError: a missing input, no images, ``outdir`` inside an input folder (without
            ``inside_ok``), two files for one output (one file named twice is planned once),
            an output that is an input, or existing
            outputs without ``overwrite``/``resume``.
    """
    if overwrite and resume:
        raise PlanError("--overwrite and --resume exclude each other")
    if not inputs:
        raise PlanError("no inputs given")
    outdir = os.path.abspath(outdir)
    check_output_folder(outdir, PlanError)
    pairs, ignored = [], 0
    for item in inputs:
        if os.path.isdir(item):
            if _inside(outdir, item) and not inside_ok:
                raise PlanError(f"{outdir}: the output folder is inside the input folder {item}; "
                                "choose another or pass --inside-input")
            files, n_ign = walk_images(item, {os.path.realpath(outdir)})
            ignored += n_ign
            pairs += [(f, os.path.join(outdir, os.path.relpath(f, item))) for f in files]
        elif os.path.isfile(item):
            from .video_views import is_video

            if is_video(item):
                raise PlanError(f"{item}: is a video; compcal video corrects it (compcal correct takes images)")
            if _inside(outdir, os.path.dirname(os.path.abspath(item))) and not inside_ok:
                raise PlanError(f"{outdir}: the output folder is the folder of the input {item}; "
                                "choose another or pass --inside-input")
            pairs.append((item, os.path.join(outdir, os.path.basename(item))))
        elif os.path.exists(item):
            raise PlanError(f"{item}: is not a regular file or folder (a FIFO, socket or device)")
        else:
            raise PlanError(f"{item}: no such file or folder")
    if not pairs:
        raise PlanError(f"no image files found in {', '.join(map(str, inputs))}")
    seen, unique = {}, []
    for src, dst in pairs:
        if os.path.realpath(src) == os.path.realpath(dst):
            raise PlanError(f"{dst}: the output would overwrite its input")
        if dst in seen:
            if os.path.realpath(seen[dst]) == os.path.realpath(src):  # one file named twice (a folder
                continue                                                 # and a glob of it): once
            raise PlanError(f"{dst}: two inputs map to this output ({seen[dst]} and {src})")
        seen[dst] = src
        unique.append((src, dst))
    pairs = unique
    cal_time = os.path.getmtime(calibration_path) if calibration_path else 0.0
    jobs, existing = [], []
    for src, dst in pairs:
        job = Job(src, dst)
        if os.path.exists(dst):
            if resume:
                if os.path.getmtime(dst) > max(os.path.getmtime(src), cal_time):
                    job.action = "skip"
            elif not overwrite:
                existing.append(dst)
        jobs.append(job)
    if existing:
        raise PlanError(f"{existing[0]}: {len(existing)} output(s) exist already; pass --overwrite or --resume")
    return jobs, ignored


def stale_partials(jobs, min_age_s=60.0):
    """Temporary files of earlier, killed runs beside the planned outputs (untouched for
    ``min_age_s`` seconds, so that a concurrent run's files are left alone)."""
    by_dir = collections.defaultdict(set)
    for j in jobs:
        by_dir[os.path.dirname(j.dst)].add(os.path.basename(j.dst))
    now, found = time.time(), []
    for folder, names in by_dir.items():
        if not os.path.isdir(folder):
            continue
        for entry in os.listdir(folder):
            if any(is_partial_of(entry, n) for n in names):
                p = os.path.join(folder, entry)
                if now - os.path.getmtime(p) >= min_age_s:
                    found.append(p)
    return found


class _Kernels:
    """The batch's correction: one prepared Corrector per (device, shape, dtype), channels beyond 4
    in chunks. ``run(device, batch)`` is what the device pool's workers call."""

    def __init__(self, calibration, opts: BatchOptions, jpeg_encoder: str = "nvimgcodec"):
        self.correctors = CorrectorCache(calibration, interp=opts.interp, border=opts.border, fill=opts.fill,
                                         what=opts.what, mode=opts.mode)
        self.quality = int(opts.quality)
        self.jpeg_encoder = jpeg_encoder  # resolved: one of gpu_jpeg.ENCODERS

    def run_jpeg(self, device, items: list, share=None) -> list:
        """Same-sized :class:`_Jpeg` items through the calling worker's own :class:`JpegCodec`:
        encoded bytes (without metadata) each, an RGB array for one left to the host's encoder
        (``share``, a :class:`~compcal_gpu.gpu_jpeg.HostShare`), None where nvImageCodec could
        not decode one."""
        codec = take_codec(device, self.jpeg_encoder)
        try:
            return codec.run(self.correctors, [it.data for it in items], self.quality,
                             [it.subsampling for it in items], items[0].shape, share)
        finally:
            give_codec(codec)

    def run_tiff(self, device, items: list, keep_tags: bool = True) -> list:
        """Same-layout :class:`~compcal_gpu.gpu_tiff.TiffItem` items through the calling worker's own
        :class:`~compcal_gpu.gpu_tiff.TiffCodec`: a TiffOutput each, None where the GPU could not
        decode one."""
        codec = take_tiff_codec(device)
        try:
            return codec.run(self.correctors, items, keep_tags)
        finally:
            give_tiff_codec(codec)

    def run_pages(self, device, images: list, batch: int) -> np.ndarray:
        """Correct a file's pages (same-shaped (H, W, C) images), ``batch`` at a time."""
        return np.concatenate([self.run(device, images[i:i + batch]) for i in range(0, len(images), batch)])

    def run(self, device, images: list) -> np.ndarray:
        """Correct same-shaped (H, W, C) images as one batch (N, H, W, C)."""
        h, w, c = images[0].shape
        if c <= 4:
            return self.correctors.staged(device, (len(images), h, w, c), images[0].dtype)(images)
        batch = np.stack(images)
        parts = [self.run(device, list(batch[..., i:i + 4])) for i in range(0, c, 4)]
        return np.concatenate(parts, axis=-1)


def _check_size(job, w, h, size):
    if (w, h) != tuple(size):
        raise ImageError(f"{job.src}: image is {w}x{h}, the calibration is for {size[0]}x{size[1]}")


@dataclass
class _Pages:
    """A file of several same-shaped images (a multi-page TIFF, a multi-part EXR): corrected as one
    batch of its own and written back page for page."""

    pages: list  # of ImageData


def _decode(job, size):
    t0 = time.perf_counter()
    pages = read_image(job.src, pages=True)
    first = pages[0].pixels
    for k, img in enumerate(pages):
        h, w = img.pixels.shape[:2]
        _check_size(job, w, h, size)
        if img.pixels.shape != first.shape or img.pixels.dtype != first.dtype:
            raise ImageError(f"{job.src}: page {k + 1} is {img.pixels.shape} {img.pixels.dtype}, page 1 "
                             f"{first.shape} {first.dtype}; only files whose pages are alike are corrected")
    return (pages[0] if len(pages) == 1 else _Pages(pages)), time.perf_counter() - t0


@dataclass
class _Jpeg:
    """A JPEG read for the GPU codec path: its bytes, chroma subsampling (OpenImageIO's name, None
    for 4:2:0 or unnamed) and metadata segments."""

    data: bytes
    subsampling: str | None
    segments: list
    shape: tuple


def _jpeg_to_jpeg(job) -> bool:
    return (os.path.splitext(job.src)[1].lower() in JPEG_EXTENSIONS
            and os.path.splitext(job.dst)[1].lower() in JPEG_EXTENSIONS)


def _read_jpeg(job, size):
    """The GPU codec path's decode stage on the host: the file's bytes, its frame header and
    metadata segments, read once. A JPEG that is not 3-component 8-bit Huffman-coded DCT (what
    nvImageCodec decodes), whose header our parser does not follow, or that ends without an EOI
    marker (cut short: nvImageCodec's decoders fill in the rest without a word), is decoded here
    by OpenImageIO instead (an ImageData), which also words the error for a broken file."""
    t0 = time.perf_counter()
    with open(job.src, "rb") as f:
        data = f.read()
    try:
        head, segments = read_header(data)
    except ValueError:
        return _decode(job, size)
    if (head.components != 3 or head.precision != 8 or not head.huffman_dct or head.height == 0
            or head.damage is not None):
        return _decode(job, size)  # (a stream cut short or damaged: OpenImageIO words the error)
    _check_size(job, head.width, head.height, size)
    return _Jpeg(data, head.subsampling, segments, (head.height, head.width, 3)), time.perf_counter() - t0


def _tiff_to_tiff(job) -> bool:
    return (os.path.splitext(job.src)[1].lower() in TIFF_EXTENSIONS
            and os.path.splitext(job.dst)[1].lower() in TIFF_EXTENSIONS)


def _read_tiff(job, size, pinned):
    """The GPU TIFF path's decode stage on the host: the file's bytes (into a pinned block on CUDA
    hosts) and its strip layout. A TIFF the GPU path does not take
    (:class:`~compcal_gpu.tiff_file.NotForGpu`), or a file it cannot read, is decoded here by
    OpenImageIO instead (an ImageData), which also words the error for a broken file."""
    t0 = time.perf_counter()
    try:
        item = read_tiff(job.src, pinned)
    except (NotForGpu, OSError):
        return _decode(job, size)
    try:
        _check_size(job, item.layout.width, item.layout.height, size)
    except ImageError:
        item.block.release()
        raise
    return item, time.perf_counter() - t0


def _write_tiff(job, out, sync=True):
    """Write a corrected TIFF (a :class:`~compcal_gpu.gpu_tiff.TiffOutput`), then give its host
    block back."""
    t0 = time.perf_counter()
    try:
        os.makedirs(os.path.dirname(job.dst), exist_ok=True)
        atomic_write_bytes(job.dst, out.parts, sync)
    finally:
        out.block.release()
    return time.perf_counter() - t0


def _write_jpeg(job, data, segments, quality=None, subsampling=None, share=None, sync=True):
    """Write a corrected JPEG: ``data`` its encoded bytes, or an RGB array to encode here first
    (then ``share.done()`` when that is over)."""
    t0 = time.perf_counter()
    try:
        if isinstance(data, np.ndarray):
            data = encode_on_host(data, quality, subsampling)
    finally:
        if share is not None:
            share.done()
    os.makedirs(os.path.dirname(job.dst), exist_ok=True)
    if isinstance(data, JpegStream):  # the Warp encoder's: header and data written without joining
        try:
            atomic_write_bytes(job.dst, data.parts(with_segments(data.head, segments)), sync)
        finally:
            data.release()
    else:
        atomic_write_bytes(job.dst, with_segments(data, segments), sync)
    return time.perf_counter() - t0


def _encode(job, pixels, spec, opts):
    """Write one corrected image, or a list of pages with their specs."""
    t0 = time.perf_counter()
    os.makedirs(os.path.dirname(job.dst), exist_ok=True)
    write_image(job.dst, pixels, spec if opts.metadata else None, quality=opts.quality, sync=opts.sync,
                png_level=opts.png_level,
                tiff_exif=exif_entries(job.src) if _tiff_to_tiff(job) and opts.metadata else None)
    return time.perf_counter() - t0


def memory_budget() -> int:
    """The default bound on the images a folder run holds at once: a quarter of the machine's
    memory, at most 8 GiB (a 100-megapixel folder would otherwise hold tens of gigabytes; 4K frames
    keep their full batches)."""
    try:
        ram = os.sysconf("SC_PHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    except (ValueError, OSError, AttributeError):  # not POSIX
        ram = 16 << 30
    return int(min(8 << 30, ram // 4))


def in_flight_cap(size, memory) -> int:
    """Images that fit ``memory`` bytes for frames of ``size`` (width, height), each counted as 4
    bytes a pixel (RGB(A) 8-bit, or fewer channels of more bits); at least 8. A run holds images
    in four places (being decoded, grouped into a batch, in the kernels, being encoded), each
    bounded by a quarter of this."""
    return max(8, int(memory // (4 * int(size[0]) * int(size[1]))))


def jpeg_on_gpu(codecs: str, n_jpeg: int, cuda: bool) -> bool:
    """Whether a job's JPEG -> JPEG files (``n_jpeg`` of them) take the GPU JPEG path: always with
    ``codecs`` "gpu", never with "cpu"; with "auto" on CUDA devices where nvImageCodec is
    installed and either this process has set its GPU codecs up already or there are at least
    :data:`GPU_JPEG_MIN_FILES` (below that the set-up costs more than the path wins)."""
    if codecs != "auto":
        return codecs == "gpu"
    return cuda and (codecs_set_up() or n_jpeg >= GPU_JPEG_MIN_FILES) and available()


def job_processes(opts: BatchOptions, n_todo: int, n_jpeg: int, gpu_jpeg: bool, cuda: bool) -> int:
    """Processes for ``n_todo`` jobs, ``n_jpeg`` of them JPEG -> JPEG: ``opts.procs``, or for 0 (auto)
    :data:`~compcal_gpu.procs.PROCS_GPU_JPEG` where at least :data:`~compcal_gpu.procs.PROCS_MIN_FILES`
    of them take the GPU JPEG path on CUDA devices, else 1; never more than the jobs."""
    from .procs import PROCS_GPU_JPEG, PROCS_MIN_FILES

    n = opts.procs
    if n == 0:
        many = gpu_jpeg and cuda and n_jpeg >= PROCS_MIN_FILES
        n = PROCS_GPU_JPEG if many else 1
    return max(1, min(n, n_todo))


def correct_files(calibration: Calibration, jobs, opts: BatchOptions | None = None, progress: Progress | None = None,
                  on_file=None, feed=None) -> BatchSummary:
    """Correct every job's input into its output. Decoding and encoding run in ``opts.jobs``
    threads each, feeding GPU batches of up to ``opts.batch`` same-shaped images; at most a few
    batches are in memory at once; with :func:`job_processes` above 1 the jobs are dealt over
    worker processes (:class:`compcal_gpu.procs.Workers`), each running this pipeline. Failures are
    collected, never raised. ``on_file(src, error)`` is called as each file ends (error None where
    its output was written, else the message that ``summary.failed`` holds). ``feed``: an iterator
    of the jobs to run, taken as the pipeline has room (:mod:`compcal_gpu.procs`: a share of a
    job dealt over processes); ``jobs`` then only informs the pipeline's set-up (thread counts)."""
    opts = opts or BatchOptions()
    todo = [j for j in jobs if j.action == "correct"]
    n_jpeg = sum(_jpeg_to_jpeg(j) for j in todo)
    if opts.codecs == "gpu" and not available() and n_jpeg:
        raise ValueError("codecs='gpu' needs nvImageCodec for JPEGs (pip install compcal-gpu[nvimgcodec])")
    devices = resolve_devices(opts.device)
    cuda = all(d.is_cuda for d in devices)
    gpu_jpeg = jpeg_on_gpu(opts.codecs, n_jpeg, cuda)
    progress = progress or Progress(len(todo), quiet=True)
    procs = job_processes(opts, len(todo), n_jpeg, gpu_jpeg, cuda) if feed is None else 1
    if procs > 1:
        from .procs import Workers

        # this process works on the files at once; the other processes join in as they start
        with Workers(calibration, opts, procs - 1) as workers:
            summary = workers.run(jobs, progress)
        progress.close()
        return summary
    gpu_tiff = opts.codecs == "gpu" or (opts.codecs == "auto" and cuda)
    encoder = opts.jpeg_encoder if opts.jpeg_encoder != "auto" else ("warp" if cuda else "nvimgcodec")
    host_encode = gpu_jpeg and opts.host_encode and encoder == "nvimgcodec"  # the Warp encoder leaves no share
    threads = write_threads = opts.jobs or os.cpu_count() or 1
    if not opts.jobs and gpu_jpeg and todo and n_jpeg == len(todo):
        # only bytes to read and write on the host: a few threads, which leave the GIL to the codec
        # workers (see GPU_JPEG_THREADS); every core writes where the host encodes part of the
        # batches (libjpeg-turbo releases the GIL)
        threads = min(threads, GPU_JPEG_THREADS[encoder])
        write_threads = write_threads if host_encode else threads
    # host encodes kept in flight on the GPU codec path: two a write thread
    share = HostShare(2 * write_threads if host_encode else 0)
    summary = BatchSummary(total=len(jobs), skipped=len(jobs) - len(todo))
    kernels = _Kernels(calibration, opts, encoder)
    t_start = time.perf_counter()
    window = max(2 * opts.batch, 2 * threads, 2 * write_threads, 2 * opts.jpeg_batch if gpu_jpeg else 0,
                 2 * opts.tiff_batch if gpu_tiff else 0)
    # large frames: fewer in flight, and batches of at most half of them
    window = min(window, in_flight_cap(calibration.size, opts.memory or memory_budget()) // 4)
    group_size = {"jpeg": opts.jpeg_batch, "tiff": opts.tiff_batch}
    started = collections.Counter()  # batches submitted by kind (the GPU codecs' first ones are smaller)

    def fail(job, exc):
        msg = str(exc) if str(exc).startswith(job.src) or str(exc).startswith(job.dst) else f"{job.src}: {exc}"
        summary.failed.append({"file": job.src, "error": msg})
        progress.update(1, failed=1)
        if on_file:
            on_file(job.src, msg)

    with fast_switching(), ThreadPoolExecutor(threads, thread_name_prefix="decode") as dpool, \
            ThreadPoolExecutor(write_threads, thread_name_prefix="encode") as epool, \
            DevicePool(devices, cuda_workers=opts.gpu_workers) as gpus:
        summary.device = ",".join(str(d) for d in gpus.devices)
        decodes = collections.deque()
        encodes = collections.deque()
        batches = collections.deque()  # (items, future, t0) on the devices, oldest first
        groups = collections.OrderedDict()  # (h, w, c, dtype) -> [(job, image)]

        def drain_encodes(limit):
            while len(encodes) > limit:
                job, fut = encodes.popleft()
                try:
                    summary.encode_s += fut.result()
                    summary.done += 1
                    progress.update(1)
                    if on_file:
                        on_file(job.src, None)
                except Exception as exc:  # noqa: BLE001 - reported per file, the batch goes on
                    fail(job, exc)

        def finish_batches(limit):
            while len(batches) > limit:
                items, fut, t0 = batches.popleft()
                try:
                    out = fut.result()
                except Exception as exc:  # noqa: BLE001 - the batch's files fail, the run goes on
                    for job, _ in items:
                        fail(job, f"correction failed: {exc}")
                    continue
                summary.kernel_s += time.perf_counter() - t0
                for i, (job, img) in enumerate(items):
                    if isinstance(img, (TiffItem, _Jpeg)) and out[i] is None:
                        # the GPU codec could not decode it: OpenImageIO's turn
                        decodes.append((job, dpool.submit(_decode, job, calibration.size)))
                    elif isinstance(img, TiffItem):
                        encodes.append((job, epool.submit(_write_tiff, job, out[i], opts.sync)))
                    elif isinstance(img, _Pages):  # the batch is this file's pages
                        encodes.append((job, epool.submit(_encode, job, list(out), [p.spec for p in img.pages],
                                                          opts)))
                    elif not isinstance(img, _Jpeg):
                        encodes.append((job, epool.submit(_encode, job, out[i], img.spec, opts)))
                    else:
                        # (the EXIF thumbnail shows the uncorrected picture: unlinked, as the host path drops it)
                        segs = [without_exif_thumbnail(g) for g in img.segments] if opts.metadata else []
                        host = isinstance(out[i], np.ndarray)
                        encodes.append((job, epool.submit(_write_jpeg, job, out[i], segs, opts.quality,
                                                          img.subsampling, share if host else None, opts.sync)))
                drain_encodes(window)

        def run_group(key):
            items = groups.pop(key)
            if key[0] == "jpeg":
                fut = gpus.submit(kernels.run_jpeg, [img for _, img in items], share)
            elif key[0] == "tiff":
                fut = gpus.submit(kernels.run_tiff, [img for _, img in items], opts.metadata)
            elif key[0] == "pages":
                fut = gpus.submit(kernels.run_pages, [p.pixels for p in items[0][1].pages], max(1, opts.batch))
            else:
                fut = gpus.submit(kernels.run, [img.pixels for _, img in items])
            batches.append((items, fut, time.perf_counter()))
            finish_batches(gpus.slots)  # a batch a worker in flight while the next decode

        def take_decode():
            job, fut = decodes.popleft()
            try:
                img, dt = fut.result()
            except Exception as exc:  # noqa: BLE001
                fail(job, exc)
                return
            summary.decode_s += dt
            if isinstance(img, _Jpeg):
                key = ("jpeg",) + img.shape
            elif isinstance(img, TiffItem):
                key = ("tiff",) + img.key
            elif isinstance(img, _Pages):  # a batch of its own
                key = ("pages", job.src)
            else:
                key = img.pixels.shape + (img.pixels.dtype.str,)
            groups.setdefault(key, []).append((job, img))
            if key[0] == "pages":
                run_group(key)
                return
            size = min(group_size.get(key[0], opts.batch), max(1, window // 2))
            if key[0] in group_size and started[key[0]] < len(opts.start_batches):
                size = min(size, int(opts.start_batches[started[key[0]]]))
            if len(groups[key]) >= size:
                started[key[0]] += 1
                run_group(key)
            elif sum(len(v) for v in groups.values()) > window:
                run_group(next(iter(groups)))  # many shapes: do not hold images forever

        for job in todo if feed is None else feed:
            if gpu_jpeg and _jpeg_to_jpeg(job):
                decodes.append((job, dpool.submit(_read_jpeg, job, calibration.size)))
            elif gpu_tiff and _tiff_to_tiff(job):
                decodes.append((job, dpool.submit(_read_tiff, job, calibration.size, cuda)))
            else:
                decodes.append((job, dpool.submit(_decode, job, calibration.size)))
            while len(decodes) > window:
                take_decode()
        for _ in range(2):  # the second round: files the GPU decoder gave back to OpenImageIO
            while decodes:
                take_decode()
            for key in list(groups):
                run_group(key)
            finish_batches(0)
        drain_encodes(0)
    summary.wall_s = time.perf_counter() - t_start
    summary.host_encoded = share.taken
    progress.close()
    return summary
