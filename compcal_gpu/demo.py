"""``compcal demo``: the whole job on built-in data.

1. Render a 1280x960 photo of a line grid through a camera-like compound distortion (blur, noise).
2. Calibrate from it (detection, lattice labelling, staged fit) and write the report.
3. Render a scene (a facade, a road, a chart, text) and photograph it through the same distortion;
   correct it with the Warp kernels (GPU when present) and measure it against the undistorted
   scene (PSNR where both are defined).
4. Make a short clip of the scene panning (H.264 with an audio track), correct it with
   ``compcal video``'s pipeline and write before/after frames.
"""
from __future__ import annotations

import os
import time

import numpy as np

from ._io import atomic_imwrite, atomic_output
from .calibration import Calibration
from .models import MODELS
from .pictures import side_by_side

__all__ = ["run_demo", "scene_image", "photograph"]

SIZE = (1280, 960)
SPACING = 40.0


def scene_image(w, h, shift=0.0) -> np.ndarray:
    """A synthetic scene (h, w, 3) uint8 BGR in ideal (undistorted) coordinates, panned by ``shift`` px."""
    import cv2

    y = np.linspace(0.0, 1.0, h)[:, None, None]
    img = (np.array([235, 200, 150]) * (1 - y) + np.array([120, 110, 100]) * y).astype(np.float32)
    img = np.ascontiguousarray(np.broadcast_to(np.clip(img + 0.5, 0, 255).astype(np.uint8), (h, w, 3)))
    s = 16  # sub-pixel drawing shift
    o = int(round(shift * s))

    def pt(x, yy):
        return int(x * s) - o, int(yy * s)

    # a facade with a regular grid of windows: straight lines make distortion obvious
    cv2.rectangle(img, pt(0.08 * w, 0.12 * h), pt(0.62 * w, 0.72 * h), (90, 110, 150), -1, cv2.LINE_AA, 4)
    for i in range(8):
        for j in range(6):
            x0, y0 = 0.1 * w + i * 0.065 * w, 0.15 * h + j * 0.09 * h
            cv2.rectangle(img, pt(x0, y0), pt(x0 + 0.045 * w, y0 + 0.06 * h), (200, 180, 60), -1, cv2.LINE_AA, 4)
    # a road with lane lines to the horizon
    road = np.array([pt(0.0, h), pt(w, h), pt(0.7 * w, 0.72 * h), pt(0.6 * w, 0.72 * h)], np.int32)
    cv2.fillPoly(img, [road], (70, 70, 70), cv2.LINE_AA, 4)
    cv2.line(img, pt(0.5 * w, h), pt(0.65 * w, 0.72 * h), (240, 240, 240), 3, cv2.LINE_AA, 4)
    # a chart: concentric circles and a colour checker
    for r in range(10, 120, 14):
        cv2.circle(img, pt(0.82 * w, 0.3 * h), r * s, (30, 30, 30), 2, cv2.LINE_AA, 4)
    for i in range(6):
        for j in range(2):
            col = tuple(int(v) for v in np.array([40 + 40 * i, 200 - 30 * i, 60 + 90 * j]))
            cv2.rectangle(img, pt(0.70 * w + i * 0.045 * w, 0.52 * h + j * 0.06 * h),
                          pt(0.74 * w + i * 0.045 * w, 0.57 * h + j * 0.06 * h), col, -1, cv2.LINE_AA, 4)
    cv2.putText(img, "compcal-gpu", (int(0.1 * w - shift), int(0.92 * h)), cv2.FONT_HERSHEY_DUPLEX, 2.0,
                (250, 250, 250), 3, cv2.LINE_AA)
    return img


def _distortion_maps(true_cal: Calibration):
    """cv2.remap maps of the photograph: distorted pixel -> ideal (scene) position."""
    w, h = true_cal.size
    ys, xs = np.mgrid[0:h, 0:w].astype(np.float64)
    ideal = true_cal.undistort(np.column_stack([xs.ravel(), ys.ravel()]))
    return (ideal[:, 0].reshape(h, w).astype(np.float32), ideal[:, 1].reshape(h, w).astype(np.float32))


def photograph(scene, maps) -> np.ndarray:
    """The scene seen through the distortion (CPU, float maps; the input side of the demo)."""
    import cv2

    return cv2.remap(scene, maps[0], maps[1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)


def _psnr(a, b, mask):
    d = (a.astype(np.float64) - b.astype(np.float64))[mask]
    mse = float(np.mean(d ** 2))
    return float("inf") if mse == 0 else 10 * np.log10(255.0 ** 2 / mse)


def _make_clip(path, maps, frames, fps=24):
    """An H.264 clip of the distorted scene panning, with a mono AAC tone track."""
    import av

    with atomic_output(path) as tmp:
        with av.open(tmp, "w", format="mp4") as out:
            v = out.add_stream("libx264", rate=fps)
            v.width, v.height, v.pix_fmt = SIZE[0], SIZE[1], "yuv420p"
            v.codec_context.options = {"crf": "20", "preset": "veryfast"}
            a = out.add_stream("aac", rate=48000)
            a.layout = "mono"
            for i in range(frames):
                f = av.VideoFrame.from_ndarray(photograph(scene_image(*SIZE, shift=4.0 * i), maps), format="bgr24")
                f.pts = i
                for p in v.encode(f):
                    out.mux(p)
            for p in v.encode():
                out.mux(p)
            n = int(48000 * frames / fps)
            t = np.arange(n) / 48000.0
            tone = (0.2 * np.sin(2 * np.pi * 440 * t)).astype(np.float32)
            for k in range(0, n, 1024):
                af = av.AudioFrame.from_ndarray(tone[None, k:k + 1024].copy(), format="fltp", layout="mono")
                af.sample_rate, af.pts = 48000, k
                for p in a.encode(af):
                    out.mux(p)
            for p in a.encode():
                out.mux(p)


def run_demo(out_dir, device=None, frames=36, log=print) -> dict:
    """Run the demo into ``out_dir``; returns the numbers it printed."""
    if int(frames) < 0:
        raise ValueError(f"frames must be 0 (no clip) or more, got {frames!r}")
    from .calibrate import calibrate_image, read_image, write_report
    from .correct import correct, resolve_device
    from .render import RenderSpec, render
    from .synthetic import camera_distortion
    from .video import VideoOptions, correct_video

    os.makedirs(out_dir, exist_ok=True)
    t0 = time.perf_counter()
    dev = resolve_device(device)
    w, h = SIZE
    m = MODELS["projective"]
    truth = Calibration(m, camera_distortion(m, w, h), SIZE)
    grid = os.path.join(out_dir, "grid.png")
    shot = render(truth, RenderSpec("lines", SIZE, SPACING, blur=1.0, noise=2.0, light=0.2, seed=1))
    atomic_imwrite(grid, shot.image)
    log(f"1. rendered a line-grid photo through a compound distortion: {grid}")

    run = calibrate_image(grid, "lines", spacing=SPACING)
    cal_path = os.path.join(out_dir, "calib.json")
    run.calibration.save(cal_path)
    write_report(run, read_image(grid), os.path.join(out_dir, "report"), device=dev)
    t3 = run.table3
    err = np.hypot(*(run.calibration.distort(shot.ideal[shot.visible]) - shot.points[shot.visible]).T)
    log(f"2. calibrated: {len(run.detection.points)} crossings, fit rms {run.fit.rms:.3f} px; grid error "
        f"{t3['distorted_mean']:.2f} px mean before, {t3['corrected_mean']:.3f} px after; model vs truth "
        f"{np.sqrt(np.mean(err ** 2)):.3f} px rms -> {cal_path}, report/")

    maps = _distortion_maps(truth)
    scene = scene_image(w, h)
    photo = photograph(scene, maps)
    tc = time.perf_counter()
    fixed = correct(photo, run.calibration, device=dev)
    t_corr = time.perf_counter() - tc
    # where both the photo and the correction saw the scene
    valid = correct(np.full((h, w, 1), 255, np.uint8), run.calibration, device=dev)[..., 0] == 255
    valid &= correct(photograph(np.full((h, w, 1), 255, np.uint8), maps), run.calibration, device=dev) == 255
    psnr_before, psnr_after = _psnr(photo, scene, valid), _psnr(fixed, scene, valid)
    for name, img in (("scene_distorted.png", photo), ("scene_corrected.png", fixed),
                      ("before_after.png", side_by_side(photo, fixed, ("before", "after")))):
        atomic_imwrite(os.path.join(out_dir, name), img)
    log(f"3. corrected a scene photo on {dev} in {1e3 * t_corr:.0f} ms: PSNR against the undistorted scene "
        f"{psnr_before:.1f} dB before, {psnr_after:.1f} dB after -> before_after.png")

    result = {"device": str(dev), "points": len(run.detection.points), "fit_rms": run.fit.rms,
              "table3": t3, "psnr_before": psnr_before, "psnr_after": psnr_after}
    if frames:
        clip = os.path.join(out_dir, "clip_distorted.mp4")
        _make_clip(clip, maps, frames)
        fixed_clip = os.path.join(out_dir, "clip_corrected.mp4")
        if os.path.exists(fixed_clip):
            os.unlink(fixed_clip)  # the demo's own output of an earlier run
        s = correct_video(clip, fixed_clip, run.calibration, VideoOptions(device=dev, crf=20, preset="veryfast"))
        if s.error:
            raise ValueError(s.error)
        import av

        with av.open(fixed_clip) as c:
            last = [f for f in c.decode(video=0)][-1].to_ndarray(format="bgr24")
        with av.open(clip) as c:
            first = [f for f in c.decode(video=0)][-1].to_ndarray(format="bgr24")
        atomic_imwrite(os.path.join(out_dir, "clip_before_after.png"), side_by_side(first, last, ("before", "after")))
        log(f"4. corrected a {s.frames}-frame clip ({s.path} planes, audio copied) at {s.fps:.0f} fps -> "
            f"{fixed_clip}")
        result.update(clip_frames=s.frames, clip_fps=s.fps)
    result["seconds"] = time.perf_counter() - t0
    log(f"done in {result['seconds']:.1f} s; open {os.path.join(out_dir, 'before_after.png')}")
    return result
