"""End-to-end throughput (issue 5): image folders and a video file, beside the CPU tools, in one run.

Folders: N 1920x1080 JPEGs, M 1920x1080 16-bit RGB TIFFs and P 1920x1080 8-bit PNGs. ``compcal correct`` (the library
call behind it) against cv2.imread + cv2.remap + cv2.imwrite on all host cores (one image per
thread, cv2's own threading off so the cores are not oversubscribed), same formats and quality.
Where the time goes: decode / kernel / encode thread-seconds from the batch summary.

Video: a 1080p H.264 clip of F frames. ``compcal video`` beside plain decode + encode through the
same PyAV pipeline with the correction left out, ``ffmpeg`` with no filter, and ``ffmpeg -vf
perspective,lenscorrection`` (an equivalent chain), all with the same encoder settings.

Usage: python bench/bench_pipeline.py [--jpegs 500] [--tiffs 200] [--pngs 0] [--frames 600] [--work DIR] [--device cuda]
"""
from __future__ import annotations

import argparse
import dataclasses
import os
import shutil
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

import compcal_gpu as cc  # noqa: E402
from compcal_gpu.batch import BatchOptions, correct_files, plan_jobs  # noqa: E402
from compcal_gpu.procs import Workers  # noqa: E402
from compcal_gpu.correct import resolve_device  # noqa: E402
from compcal_gpu.demo import _distortion_maps, photograph, scene_image  # noqa: E402
from compcal_gpu.models import MODELS  # noqa: E402
from compcal_gpu.synthetic import camera_distortion  # noqa: E402

W, H = 1920, 1080
CRF, PRESET = "20", "veryfast"


def make_inputs(work, n_jpeg, n_tiff, threads, n_png=0):
    import cv2

    m = MODELS["projective"]
    truth = cc.Calibration(m, camera_distortion(m, W, H), (W, H))
    maps = _distortion_maps(truth)
    jdir, tdir, pdir = (os.path.join(work, d) for d in ("jpeg", "tiff", "png"))
    for d in (jdir, tdir, pdir):
        os.makedirs(d, exist_ok=True)
    base = photograph(scene_image(W + 400, H), (maps[0] + 0, maps[1]))

    def one(i):
        img = np.roll(base, 3 * i, axis=1)
        if i < n_jpeg:
            cv2.imwrite(os.path.join(jdir, f"f{i:04d}.jpg"), img, [cv2.IMWRITE_JPEG_QUALITY, 90])
        if i < n_tiff:
            cv2.imwrite(os.path.join(tdir, f"t{i:04d}.tif"), img.astype(np.uint16) * 257)
        if i < n_png:
            cv2.imwrite(os.path.join(pdir, f"p{i:04d}.png"), img)

    with ThreadPoolExecutor(threads) as pool:
        list(pool.map(one, range(max(n_jpeg, n_tiff, n_png))))
    return truth, maps, jdir, tdir, pdir


def codec_stages() -> dict:
    """Seconds in each stage of the GPU codec paths so far, summed over the pooled codecs."""
    from compcal_gpu import gpu_jpeg, gpu_tiff

    tot = {}
    for c in gpu_jpeg._pool.idle() + gpu_tiff._pool.idle():
        for k, v in c.stage_s.items():
            tot[k] = tot.get(k, 0.0) + v
    return tot


def bench_folder(label, folder, cal, cal_path, work, device, threads, batch, variants, cli_procs=(),
                 cli_codecs=("auto",)):
    """cv2's job once, then compcal under each of ``variants`` ((name, BatchOptions fields) pairs),
    then whole ``compcal correct`` commands with each of ``cli_procs``."""
    import cv2

    mx, my = cc.remap_maps(cal, (W, H))
    ref = os.path.join(work, "ref_" + os.path.basename(folder))
    os.makedirs(ref, exist_ok=True)
    cv2.setNumThreads(1)

    def one(name):
        img = cv2.imread(os.path.join(folder, name), cv2.IMREAD_UNCHANGED)
        o = cv2.remap(img, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
        params = [cv2.IMWRITE_JPEG_QUALITY, 95] if name.endswith(".jpg") else []
        cv2.imwrite(os.path.join(ref, name), o, params)

    names = sorted(os.listdir(folder))
    t0 = time.perf_counter()
    with ThreadPoolExecutor(threads) as pool:
        list(pool.map(one, names))
    t_cv = time.perf_counter() - t0
    cv2.setNumThreads(-1)
    shutil.rmtree(ref, ignore_errors=True)
    n = len(names)
    print(f"{label}: {n} files; cv2 imread+remap+imwrite on {threads} threads {n / t_cv:8.1f} files/s ({t_cv:.2f} s)",
          flush=True)
    out = os.path.join(work, "out_" + os.path.basename(folder))
    jobs, _ = plan_jobs([folder], out, cal_path)
    first = None
    for vname, fields in variants:
        fields = dict(fields)
        pool = fields.pop("pool", False)
        o = BatchOptions(**{"batch": batch, "jobs": threads, "device": device, **fields})
        # warm-up (CUDA context, kernel build or cache load, codec set-up) on a batch for each
        # GPU worker, untimed: each worker's first batch sets up its codecs (about 0.17 s each);
        # for a pool of worker processes, each process's GPU workers
        warm = os.path.join(work, "warm")
        per = max(o.batch, max(o.jpeg_batch, o.tiff_batch) if o.codecs != "cpu" else 0)
        workers = Workers(cal, o, o.procs - 1) if pool else None  # (this process works too)
        warm_jobs = plan_jobs([os.path.join(folder, nm) for nm in names[:per * o.gpu_workers * (o.procs if pool
                                                                                                  else 1)]],
                              warm, cal_path)[0]
        if workers:  # the workers alone first (else this process takes the files before they start)
            workers.run(warm_jobs, local=False)
            shutil.rmtree(warm, ignore_errors=True)
        correct_files(cal, warm_jobs, dataclasses.replace(o, procs=1))
        shutil.rmtree(warm, ignore_errors=True)
        shutil.rmtree(out, ignore_errors=True)
        before = codec_stages()
        if workers:
            s = workers.run(jobs)
            workers.close()
        else:
            s = correct_files(cal, jobs, o)
        assert not s.failed, s.failed[:3]
        stages = {k: v - before.get(k, 0.0) for k, v in codec_stages().items()}
        print(f"    compcal, {vname:<42} {s.files_per_s:8.1f} files/s ({s.wall_s:.2f} s)   ratio to cv2 "
              f"{s.files_per_s / (n / t_cv):.2f}x", flush=True)
        print(f"        on {s.device}, jobs={o.jobs}, {s.host_encoded} encoded on the host: thread-seconds "
              f"decode/read {s.decode_s:.1f}, device batches (submission to result) {s.kernel_s:.2f}, encode/write "
              f"{s.encode_s:.1f}; per file {1e3 * s.decode_s / n:.1f} / {1e3 * s.encode_s / n:.1f} ms", flush=True)
        if any(v > 0 for v in stages.values()):
            print("        GPU codec workers' thread-seconds: " + ", ".join(f"{k} {v:.2f}" for k, v in stages.items()
                                                                          if v > 0), flush=True)
        # the outputs against the first variant's (a check that every path corrects the same way)
        got = [cv2.imread(os.path.join(out, nm), cv2.IMREAD_UNCHANGED).astype(np.int32) for nm in (names[0], names[-1])]
        if first is None:
            first = got
        else:
            d = [np.abs(a - b) for a, b in zip(got, first)]
            print(f"        outputs vs the first variant's (2 files): mean |d| {np.mean([x.mean() for x in d]):.3f}, "
                  f"99th percentile {max(np.percentile(x, 99) for x in d):.0f}, max {max(x.max() for x in d)}", flush=True)
        shutil.rmtree(out, ignore_errors=True)
    if cli_procs:  # whole `compcal correct` commands, start-up included (the interpreter, Warp, workers)
        for procs in cli_procs:
            for codecs in cli_codecs:
                shutil.rmtree(out, ignore_errors=True)
                cmd = [sys.executable, "-m", "compcal_gpu.cli", "correct", folder, "-c", cal_path, "-o", out,
                       "--device", device, "--quiet", "--procs", str(procs), "--codecs", codecs]
                t0 = time.perf_counter()
                subprocess.run(cmd, check=True)
                t = time.perf_counter() - t0
                print(f"    `compcal correct --procs {procs} --codecs {codecs}` (0: auto), wall clock from the "
                      f"command's start: {n / t:8.1f} files/s ({t:.2f} s)   ratio to cv2 {n / t / (n / t_cv):.2f}x",
                      flush=True)
        shutil.rmtree(out, ignore_errors=True)


def make_clip(path, maps, frames):
    import av

    scene = scene_image(W + 2 * frames, H)
    with av.open(path, "w") as out:
        v = out.add_stream("libx264", rate=30)
        v.width, v.height, v.pix_fmt = W, H, "yuv420p"
        v.codec_context.options = {"crf": "18", "preset": "veryfast"}
        base = photograph(scene, maps)
        for i in range(frames):
            f = av.VideoFrame.from_ndarray(np.ascontiguousarray(base[:, 2 * i:2 * i + W]) if base.shape[1] > W else base,
                                           format="bgr24")
            f.pts = i
            for p in v.encode(f):
                out.mux(p)
        for p in v.encode():
            out.mux(p)


class _PassThrough:
    """The video pipeline's corrector interface with the correction left out (plain decode + encode):
    the same host copies as compcal video's (planes into a buffer, then into new frames)."""

    path = "yuv420"

    def __init__(self, pix_fmt="yuv420p"):
        self.pix_fmt, self.layout = pix_fmt, "nv12" if pix_fmt == "nv12" else "i420"

    def run(self, device, frames):
        from compcal_gpu.video import frame_from, frame_into

        buf = np.empty((len(frames), H * 3 // 2, W), np.uint8)
        for f, b in zip(frames, buf):
            frame_into(f, b, self.layout)
        return [frame_from(b, self.pix_fmt, self.layout) for b in buf]


def ffmpeg_exe():
    """FFmpeg from imageio-ffmpeg's wheel (made executable if unpacked without its mode), else PATH."""
    try:
        import imageio_ffmpeg

        exe = imageio_ffmpeg.get_ffmpeg_exe()
        if not os.access(exe, os.X_OK):
            os.chmod(exe, 0o755)
        return exe
    except Exception:  # noqa: BLE001 - any failure: fall back to PATH
        return shutil.which("ffmpeg")


def ffmpeg_chain(cal):
    """perspective + lenscorrection approximating the calibration (for the speed comparison)."""
    full = cal.model.expand(cal.params)
    k, xc, yc = full[:3]
    proj = cc.MODELS["projective"]
    planar = cc.Calibration("projective", proj.restrict(np.concatenate([[0.0, xc, yc], full[3:]])), cal.size)
    corners = planar.distort(np.array([[0, 0], [W - 1, 0], [0, H - 1], [W - 1, H - 1]], float))
    pers = ":".join(f"x{i}={x:.2f}:y{i}={y:.2f}" for i, (x, y) in enumerate(corners))
    r2 = (W / 2) ** 2 + (H / 2) ** 2  # lenscorrection's radius is relative to the half diagonal
    return f"perspective={pers}:interpolation=linear,lenscorrection=cx={xc / W:.4f}:cy={yc / H:.4f}:k1={k * r2:.5f}:k2=0"


def x264_stream(out, rate, pix_fmt="yuv420p"):
    """A 1080p 4:2:0 (``pix_fmt``) libx264 stream on ``out`` with the benchmark's settings and, as
    compcal video sets them, frame + slice threads on every core."""
    v = out.add_stream("libx264", rate=rate)
    v.width, v.height, v.pix_fmt = W, H, pix_fmt
    v.codec_context.options = {"crf": CRF, "preset": PRESET}
    v.codec_context.thread_count = 0
    v.codec_context.thread_type = "AUTO"
    return v


def bench_video(work, cal, maps, frames, device, batch):
    from compcal_gpu.video import VideoOptions, VideoSummary, _run_pipeline, correct_video  # noqa: F401
    import av

    clip = os.path.join(work, "clip.mp4")
    make_clip(clip, maps, frames)
    opts = VideoOptions(device=device, crf=float(CRF), preset=PRESET, batch=batch)
    cc.correct_yuv420(np.zeros((batch, H * 3 // 2, W), np.uint8), cal, device=device)  # warm-up, untimed
    from compcal_gpu.progress import Progress
    from compcal_gpu.video import _current_context, _hwaccel

    rows = {}
    decoded = {}
    decoders = ("auto", "gpu", "cpu") if device.startswith("cuda") else ("cpu",)
    for dec in decoders:
        out = os.path.join(work, f"c_{dec}.mp4")
        s = correct_video(clip, out, cal, dataclasses.replace(opts, decoder=dec))
        assert s.error is None and s.frames == frames, s
        rows[f"compcal video, decoder {dec} (decoded on the {s.decoder}, {s.pix_fmt})"] = s.wall_s
        with av.open(out) as c:
            decoded[dec] = [f.to_ndarray(format="yuv420p") for k, f in zip(range(60), c.decode(c.streams.video[0]))]
        if dec == decoders[0]:  # compcal video's defaults
            main_row, main_s = list(rows)[-1], s
    s = main_s
    if "gpu" in decoded:
        d = np.mean([np.abs(a.astype(int) - b).mean() for a, b in zip(decoded["gpu"], decoded["cpu"])])
        print(f"    outputs decoded with --decoder gpu vs cpu (first 60 frames): mean |d| {d:.4f}", flush=True)
    # the same pipeline (same decoder), correction left out
    for dec in decoders[-2:]:
        hw, fmt, hw_dev = _hwaccel(dataclasses.replace(opts, decoder=dec), clip, "yuv420p")
        t0 = time.perf_counter()
        with _current_context(hw_dev):
            inp = av.open(clip, hwaccel=hw)
        with inp, av.open(os.path.join(work, "p.mp4"), "w") as o:
            vin = inp.streams.video[0]
            vin.thread_type = "AUTO"
            vout = x264_stream(o, vin.average_rate, fmt or "yuv420p")
            vout.time_base = vout.codec_context.time_base = vin.time_base
            summ = VideoSummary(clip, "p.mp4")
            _run_pipeline(inp, vin, o, vout, {}, _PassThrough(fmt or "yuv420p"), opts, summ,
                          Progress(None, quiet=True), vin.codec_context)
        rows[f"PyAV decode + encode, same pipeline, no correction, decoder {dec}"] = time.perf_counter() - t0
        if (hw is not None) == (main_s.decoder == "gpu"):
            plain_row = list(rows)[-1]
    exe = ffmpeg_exe()
    if exe:
        enc = ["-c:v", "libx264", "-crf", CRF, "-preset", PRESET, "-an"]
        for label, vf in (("ffmpeg decode + encode, no filter", []),
                          ("ffmpeg -vf perspective,lenscorrection", ["-vf", ffmpeg_chain(cal)])):
            t0 = time.perf_counter()
            r = subprocess.run([exe, "-y", "-loglevel", "error", "-i", clip] + vf + enc + [os.path.join(work, "f.mp4")],
                               capture_output=True, text=True)
            if r.returncode:
                print(f"    {label}: ffmpeg failed: {r.stderr.strip()[:300]}", flush=True)
                continue
            rows[label] = time.perf_counter() - t0
    print(f"video 1920x1080 H.264, {frames} frames, libx264 crf {CRF} preset {PRESET} (compcal on {device}, "
          f"{s.path} planes, batch {batch}):", flush=True)
    for label, t in rows.items():
        print(f"    {label:<55} {frames / t:8.1f} fps  ({t:.2f} s)", flush=True)
    plain = rows[plain_row]
    rows["compcal video"] = rows[main_row]
    print(f"    correction adds {100 * (rows['compcal video'] / plain - 1):+.1f} % to plain decode + encode (same "
          f"pipeline and decoder); batches on the device, submission to result: {s.kernel_s:.2f} s", flush=True)
    for dec in decoders[1:-1]:  # the other decoder than compcal video's default
        c_row = [r for r in rows if r.startswith(f"compcal video, decoder {dec}")][0]
        p_row = f"PyAV decode + encode, same pipeline, no correction, decoder {dec}"
        print(f"    with --decoder {dec}: correction adds {100 * (rows[c_row] / rows[p_row] - 1):+.1f} %; "
              f"{rows.get('ffmpeg -vf perspective,lenscorrection', float('nan')) / rows[c_row]:.2f}x the filter chain",
              flush=True)
    if "ffmpeg -vf perspective,lenscorrection" in rows and "ffmpeg decode + encode, no filter" in rows:
        print(f"    compcal video vs ffmpeg filter chain: "
              f"{rows['ffmpeg -vf perspective,lenscorrection'] / rows['compcal video']:.2f}x faster; vs ffmpeg "
              f"without filter {rows['ffmpeg decode + encode, no filter'] / rows['compcal video']:.2f}x", flush=True)


def video_stages(work, frames):
    """Where a plain PyAV decode + encode loses to the ffmpeg tool: each stage alone, both ways."""
    import av

    clip = os.path.join(work, "clip.mp4")
    rows = {}
    for label, ttype in (("PyAV decode only, thread_type AUTO", "AUTO"), ("PyAV decode only, default threads", None)):
        t0 = time.perf_counter()
        with av.open(clip) as inp:
            vin = inp.streams.video[0]
            if ttype:
                vin.thread_type = ttype
            n = sum(1 for _ in inp.decode(vin))
        rows[label] = (n, time.perf_counter() - t0)
    with av.open(clip) as inp:
        vin = inp.streams.video[0]
        vin.thread_type = "AUTO"
        t0 = time.perf_counter()
        planes = [f.to_ndarray(format="yuv420p") for f in inp.decode(vin)]
        rows["PyAV decode + to_ndarray(yuv420p)"] = (len(planes), time.perf_counter() - t0)
    # the encoder alone under the thread settings compcal video uses (AUTO, 0) and others
    for ttype, count in (("AUTO", 0), ("FRAME", 0), ("SLICE", 0), ("AUTO", os.cpu_count())):
        t0 = time.perf_counter()
        with av.open(os.path.join(work, "e.mp4"), "w") as o:
            v = x264_stream(o, 30)
            v.codec_context.thread_type, v.codec_context.thread_count = ttype, count
            for i, a in enumerate(planes):
                f = av.VideoFrame.from_ndarray(a, format="yuv420p")
                f.pts = i
                for p in v.encode(f):
                    o.mux(p)
            for p in v.encode():
                o.mux(p)
        rows[f"PyAV encode only (from_ndarray + libx264, thread_type {ttype}, count {count})"] = (
            len(planes), time.perf_counter() - t0)
    # decode -> encode in one Python thread: decoded frames straight in, then through ndarrays
    for label, via_array in (("PyAV decode -> encode, decoded frames straight in (one thread)", False),
                             ("PyAV decode -> to_ndarray -> from_ndarray -> encode (one thread)", True)):
        t0 = time.perf_counter()
        n = 0
        with av.open(clip) as inp, av.open(os.path.join(work, "s.mp4"), "w") as o:
            vin = inp.streams.video[0]
            vin.thread_type = "AUTO"
            v = x264_stream(o, vin.average_rate)
            v.time_base = v.codec_context.time_base = vin.time_base
            for f in inp.decode(vin):
                g = f
                if via_array:
                    g = av.VideoFrame.from_ndarray(f.to_ndarray(format="yuv420p"), format="yuv420p")
                    g.pts, g.time_base = f.pts, f.time_base
                for p in v.encode(g):
                    o.mux(p)
                n += 1
            for p in v.encode():
                o.mux(p)
        rows[label] = (n, time.perf_counter() - t0)
    exe = ffmpeg_exe()
    if exe:
        t0 = time.perf_counter()
        subprocess.run([exe, "-loglevel", "error", "-i", clip, "-f", "null", "-"], check=True)
        rows["ffmpeg decode only (-f null)"] = (frames, time.perf_counter() - t0)
        raw = os.path.join(work, "raw.yuv")
        with open(raw, "wb") as fh:
            for a in planes:
                fh.write(a.tobytes())
        t0 = time.perf_counter()
        subprocess.run([exe, "-y", "-loglevel", "error", "-f", "rawvideo", "-pix_fmt", "yuv420p", "-s", f"{W}x{H}",
                        "-r", "30", "-i", raw, "-c:v", "libx264", "-crf", CRF, "-preset", PRESET,
                        os.path.join(work, "e2.mp4")], check=True)
        rows["ffmpeg encode only (raw yuv420p file in)"] = (frames, time.perf_counter() - t0)
        os.remove(raw)
    print("video stages alone:", flush=True)
    for label, (n, t) in rows.items():
        print(f"    {label:<66} {n / t:8.1f} fps  ({t:.2f} s)", flush=True)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--jpegs", type=int, default=500)
    ap.add_argument("--tiffs", type=int, default=200)
    ap.add_argument("--pngs", type=int, default=0)
    ap.add_argument("--frames", type=int, default=600)
    ap.add_argument("--work", default="/tmp/compcal-bench")
    ap.add_argument("--device", default=None)
    ap.add_argument("--batch", type=int, default=8)
    ap.add_argument("--threads", type=int, default=os.cpu_count())
    ap.add_argument("--video-stages", action="store_true", help="also time each video stage alone")
    ap.add_argument("--cli-procs", default="1,4,0,1,4,0", help="--procs of the whole-command JPEG rows (GPU)")
    ap.add_argument("--cli-codecs", default="auto", help="--codecs of each whole-command row (e.g. auto,cpu)")
    ap.add_argument("--jpeg-rows", choices=["all", "cli"], default="all",
                    help="cli: only cv2's job and whole `compcal correct` commands for the JPEG folder")
    args = ap.parse_args()
    device = str(resolve_device(args.device))
    shutil.rmtree(args.work, ignore_errors=True)
    os.makedirs(args.work)
    t0 = time.perf_counter()
    truth, maps, jdir, tdir, pdir = make_inputs(args.work, args.jpegs, args.tiffs, args.threads, args.pngs)
    print(f"inputs made in {time.perf_counter() - t0:.1f} s; device {device}; {args.threads} host threads", flush=True)
    cal = truth
    cal_path = os.path.join(args.work, "calib.json")
    cal.save(cal_path)
    if args.jpegs:
        from compcal_gpu.gpu_jpeg import available

        variants = [("host codecs (OpenImageIO), 2 workers a GPU", {"codecs": "cpu"})]
        if available() and device.startswith("cuda"):
            # jobs 0: compcal's own default threads (GPU_JPEG_THREADS); procs 0 (auto): this process
            # and 3 workers (PROCS_GPU_JPEG) for this folder, the workers started inside the timing
            # as in a `compcal correct` run; "pool": procs - 1 workers started and warmed up before
            # the timing (compcal_gpu.procs.Workers), this process working beside them
            one = {"codecs": "gpu", "jobs": 0, "procs": 1}
            variants += [("GPU codecs, 1 process (Warp encoder, batch 32, 8+8 threads)", one),
                         ("GPU codecs, 1 process, --no-sync", dict(one, sync=False)),
                         ("GPU codecs, 4 processes, workers started in the timing", {"codecs": "gpu", "jobs": 0,
                                                                                     "procs": 4}),
                         ("GPU codecs, 4 processes, warm", {"codecs": "gpu", "jobs": 0, "procs": 4, "pool": True}),
                         ("GPU codecs, 3 processes, warm", {"codecs": "gpu", "jobs": 0, "procs": 3, "pool": True}),
                         ("GPU codecs, 5 processes, warm", {"codecs": "gpu", "jobs": 0, "procs": 5, "pool": True}),
                         ("GPU codecs, 4 processes, warm, 4+4 threads", {"codecs": "gpu", "jobs": 4, "procs": 4,
                                                                         "pool": True}),
                         ("GPU codecs, 4 processes, warm, --no-sync", {"codecs": "gpu", "jobs": 0, "procs": 4,
                                                                       "pool": True, "sync": False}),
                         ("nvImageCodec encoder, 1 process, 4+4 threads", {"codecs": "gpu", "jobs": 0, "procs": 1,
                                                                           "jpeg_encoder": "nvimgcodec"}),
                         ("GPU codecs, 1 process again", one),
                         ("GPU codecs, 4 processes, workers started in the timing, again",
                          {"codecs": "gpu", "jobs": 0, "procs": 4}),
                         ("GPU codecs, 4 processes, warm, again", {"codecs": "gpu", "jobs": 0, "procs": 4,
                                                                   "pool": True})]
            if os.environ.get("BENCH_WARP"):  # the Warp encoder's tuning rows, alternating with nvImageCodec's
                variants = variants[:1] + [
                    ("Warp encoder, batch 32", {"codecs": "gpu", "jobs": 0, "jpeg_encoder": "warp", "jpeg_batch": 32}),
                    ("nvImageCodec, batch 32", {"codecs": "gpu", "jobs": 0, "jpeg_batch": 32,
                                                "jpeg_encoder": "nvimgcodec"}),
                    ("Warp encoder, batch 16", {"codecs": "gpu", "jobs": 0, "jpeg_encoder": "warp", "jpeg_batch": 16}),
                    ("Warp encoder, batch 32, 3 workers", {"codecs": "gpu", "jobs": 0, "jpeg_encoder": "warp",
                                                            "jpeg_batch": 32, "gpu_workers": 3}),
                    ("Warp encoder, batch 32, 8+8 threads", {"codecs": "gpu", "jobs": 8, "jpeg_encoder": "warp",
                                                              "jpeg_batch": 32}),
                    ("Warp encoder, batch 32 again", {"codecs": "gpu", "jobs": 0, "jpeg_encoder": "warp",
                                                      "jpeg_batch": 32}),
                    ("defaults (Warp encoder, batch 32, 8+8 threads)", {"codecs": "gpu", "jobs": 0}),
                    ("nvImageCodec, batch 32 again", {"codecs": "gpu", "jobs": 0, "jpeg_batch": 32,
                                                      "jpeg_encoder": "nvimgcodec"})]
            if os.environ.get("BENCH_MORE"):  # tuning rows
                variants += [("split, 8 threads", {"codecs": "gpu", "jobs": 8, "host_encode": True}),
                             ("split, 4 threads", {"codecs": "gpu", "jobs": 4, "host_encode": True}),
                             ("GPU codecs, 1 worker", {"codecs": "gpu", "jobs": 0, "gpu_workers": 1}),
                             ("GPU codecs, 3 workers", {"codecs": "gpu", "jobs": 0, "gpu_workers": 3}),
                             ("GPU codecs, batch 32, 3 workers", {"codecs": "gpu", "jobs": 0, "gpu_workers": 3,
                                                                  "jpeg_batch": 32}),
                             ("GPU codecs, batch 16", {"codecs": "gpu", "jobs": 0, "jpeg_batch": 16}),
                             ("GPU codecs, batch 32 again", {"codecs": "gpu", "jobs": 0, "jpeg_batch": 32})]
        if args.jpeg_rows == "cli":  # cv2's job and whole commands only (a large folder: where auto takes processes)
            variants = []
        bench_folder("1920x1080 JPEG (q90 in, q95 out)", jdir, cal, cal_path, args.work, device, args.threads,
                     args.batch, variants, [int(v) for v in args.cli_procs.split(",")] if device.startswith("cuda")
                     else (), args.cli_codecs.split(","))
    if args.tiffs:
        variants = [("host codecs (OpenImageIO), 2 workers a GPU", {"codecs": "cpu"})]
        if device.startswith("cuda"):
            variants += [("GPU codecs (our LZW kernels), batch 32", {"codecs": "gpu"}),
                         ("GPU codecs, 3 processes, warm", {"codecs": "gpu", "procs": 3, "pool": True}),
                         ("GPU codecs, 3 processes, warm, 8+8 threads", {"codecs": "gpu", "jobs": 8, "procs": 3,
                                                                         "pool": True}),
                         ("GPU codecs, --no-sync", {"codecs": "gpu", "sync": False}),
                         ("host codecs, --no-sync", {"codecs": "cpu", "sync": False}),
                         ("GPU codecs, 8+8 threads, --no-sync", {"codecs": "gpu", "jobs": 8, "sync": False}),
                         ("GPU codecs, batch 32 again", {"codecs": "gpu"}),
                         ("GPU codecs, full-size first batches", {"codecs": "gpu", "start_batches": ()}),
                         ("GPU codecs, --no-sync again", {"codecs": "gpu", "sync": False})]
        bench_folder("1920x1080 16-bit RGB TIFF (LZW)", tdir, cal, cal_path, args.work, device, args.threads, args.batch,
                     variants)
    if args.pngs:  # host codecs only; the zlib level is what differs (libpng's default is 6)
        variants = [("host codecs, --png-level 1 (default)", {"codecs": "cpu"}),
                    ("host codecs, --png-level 6 (libpng's default)", {"codecs": "cpu", "png_level": 6}),
                    ("host codecs, --png-level 1 again", {"codecs": "cpu"})]
        bench_folder("1920x1080 8-bit RGB PNG", pdir, cal, cal_path, args.work, device, args.threads, args.batch,
                     variants)
    if args.frames:
        bench_video(args.work, cal, maps, args.frames, device, args.batch)
        if args.video_stages:
            video_stages(args.work, args.frames)
    shutil.rmtree(args.work, ignore_errors=True)


if __name__ == "__main__":
    main()
