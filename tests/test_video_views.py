"""Calibrating from a video of a chessboard turned in front of one camera (compcal calibrate CLIP)."""
import json

import numpy as np
import pytest

import compcal_gpu as cc
from compcal_gpu.cli import main
from compcal_gpu.models import MODELS
from compcal_gpu.video_views import calibrate_video, pick_frames

W, H, F = 320, 240, 420.0


def _truth():
    from compcal_gpu.synthetic import camera_distortion

    return camera_distortion(MODELS["projective+k2"], W, H, None)


def _write_clip(path, frames, blank=False):
    """A clip of a 9x6-corner chessboard turning about two axes (up to 25 degrees) and moving in front
    of a pinhole camera of focal length F with the truth's lens, H.264, noise 1 grey level."""
    import av

    from compcal_gpu.render import RenderSpec, render
    from compcal_gpu.synthetic import tilted

    m = MODELS["projective+k2"]
    base = _truth()
    with av.open(str(path), "w") as out:
        v = out.add_stream("libx264", rate=24)
        v.width, v.height, v.pix_fmt = W, H, "yuv420p"
        v.options = {"crf": "16"}
        for k in range(frames):
            a = 2 * np.pi * k / frames
            cal = cc.Calibration(m, tilted(m, base, [25 * np.sin(a), 25 * np.cos(a), 8 * np.sin(2 * a)], F), (W, H))
            spec = RenderSpec("chessboard", (W, H), 15.0, extent=(-5, 5, -3, 4), noise=1.0, supersample=2, seed=k,
                              origin=((W - 1) / 2 + 25 * np.cos(a), (H - 1) / 2 + 18 * np.sin(a)))
            img = np.full((H, W), 128, np.uint8) if blank else render(cal, spec).image
            frame = av.VideoFrame.from_ndarray(np.repeat(img[..., None], 3, axis=2), format="rgb24")
            for p in v.encode(frame):
                out.mux(p)
        for p in v.encode():
            out.mux(p)


@pytest.fixture(scope="module")
def clip(tmp_path_factory):
    path = tmp_path_factory.mktemp("clip") / "board.mp4"
    _write_clip(path, 16)
    return path


def test_video_of_a_turning_board_gives_back_its_camera(clip):
    seen = []
    run, preview = calibrate_video(clip, "chessboard", None, None, "projective+k2", "rigid", max_frames=6,
                                   progress=lambda done, total: seen.append((done, total)))
    fit = run.calibration.fit
    assert fit["focal_px"] == pytest.approx(F, rel=0.01)
    truth = cc.Calibration("projective+k2", _truth(), (W, H)).coefficients
    co = run.calibration.coefficients
    assert np.hypot(co["xc"] - truth["xc"], co["yc"] - truth["yc"]) < 2.0
    names = [v["name"] for v in fit["views"]]
    assert len(names) == 6 == len(set(names)) and all(n.startswith("board.mp4 frame ") for n in names)
    assert preview.shape == (H, W) and preview.dtype == np.uint8
    assert seen[0] == (0, 16) and seen[-1] == (16, 16)  # every frame of a short clip searched
    assert run.calibration.source["name"] == "board.mp4"


def test_frames_are_picked_for_their_spread_of_poses(clip):
    # four frames of the 16: farthest-point sampling over where the board lies and how it turns
    # picks ones spread around the cycle, never two neighbours
    from compcal_gpu.detect import detect
    from compcal_gpu.video_views import _frame

    found = [(n, detect(_frame(clip, n), "chessboard"), 1.0) for n in range(16)]
    picked = pick_frames(found, (W, H), 4)
    assert len(picked) == 4
    steps = np.diff(sorted(picked) + [sorted(picked)[0] + 16])
    assert steps.min() >= 2, picked


def test_calibrate_command_takes_a_video(clip, tmp_path, capsys):
    out, rep = tmp_path / "cam.json", tmp_path / "rep"
    assert main(["calibrate", str(clip), "--target", "chessboard", "--planes", "rigid", "--model", "projective+k2",
                 "--frames", "5", "-o", str(out), "--report", str(rep), "--quiet"]) == 0
    text = capsys.readouterr().out
    assert "in 5 photos" in text and "focal length" in text
    fit = json.loads(out.read_text())["fit"]
    assert len(fit["views"]) == 5 and abs(fit["focal_px"] - F) < 0.02 * F
    assert (rep / "coverage.png").exists() and "board.mp4 frame" in (rep / "summary.txt").read_text()
    assert main(["info", str(out)]) == 0
    info = capsys.readouterr().out
    assert "5 photos (--planes rigid): board.mp4 frame " in info and " tilt 25 deg" in info


def test_video_refusals(tmp_path, capsys):
    junk = tmp_path / "junk.mp4"
    junk.write_bytes(b"not a video at all")
    out = tmp_path / "c.json"
    assert main(["calibrate", str(junk), "--target", "chessboard", "-o", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and str(junk) in err and "not a readable video" in err
    blank = tmp_path / "blank.mp4"
    _write_clip(blank, 4, blank=True)
    assert main(["calibrate", str(blank), "--target", "chessboard", "-o", str(out)]) == 2
    err = [line for line in capsys.readouterr().err.splitlines() if line.startswith("compcal: error")]
    assert len(err) == 1 and "found in 0 of the 4 frames searched" in err[0] and str(blank) in err[0]
    assert main(["calibrate", str(blank), "--target", "chessboard", "--frames", "1", "-o", str(out)]) == 2
    assert "--frames must be at least 2" in capsys.readouterr().err
    assert not out.exists()
    with pytest.raises(ValueError, match="max_detect must be an integer of at least 2, got 0"):
        calibrate_video(blank, max_detect=0)
    assert main(["calibrate", str(blank), "--target", "auto", "-o", str(out)]) == 2
    assert "for a video (not 'auto'" in capsys.readouterr().err


def test_calibrate_views_refusals(clip):
    from dataclasses import replace

    from compcal_gpu.calibrate import calibrate_views
    from compcal_gpu.detect import detect
    from compcal_gpu.video_views import _frame

    a, b = (detect(_frame(clip, n), "chessboard") for n in (0, 4))
    with pytest.raises(ValueError, match="one length of at least 2, got 1, 1 and 1"):
        calibrate_views([a], ["a"], ["h"])
    with pytest.raises(ValueError, match="several sizes"):
        calibrate_views([a, replace(b, image_size=(640, 480))], ["a", "b"], ["h", "h"])
    with pytest.raises(ValueError, match="model must be one of"):
        calibrate_views([a, b], ["a", "b"], ["h", "h"], model="paper")


def test_check_takes_a_video(clip, tmp_path, capsys):
    # frames of the clip under the calibration from it are within the tolerance; under another lens
    # (k tripled) they are not at a tolerance of 0.1 px (the fit's rms is 0.03); a frame's report picture is written
    cam = tmp_path / "cam.json"
    assert main(["calibrate", str(clip), "--target", "chessboard", "--planes", "rigid", "--model", "projective+k2",
                 "--frames", "6", "-o", str(cam), "--quiet"]) == 0
    capsys.readouterr()
    rep = tmp_path / "rep"
    assert main(["check", "-c", str(cam), "--target", "chessboard", "--planes", "rigid", "--frames", "3", "--json",
                 "--report", str(rep), str(clip)]) == 0
    rows = json.loads(capsys.readouterr().out)["images"]
    assert len(rows) == 3 and all(r["within"] and r["image"].startswith(f"{clip} frame ") for r in rows)
    assert len(list(rep.glob("board.mp4_frame_*.check.png"))) == 3
    cal = cc.Calibration.load(cam)
    other = tmp_path / "other.json"
    p = cal.params.copy()
    p[cal.model.slots.index("k")] *= 3.0
    cc.Calibration(cal.model, p, cal.size, cal.spacing, cal.origin, dict(cal.fit)).save(other)
    assert main(["check", "-c", str(other), "--target", "chessboard", "--planes", "rigid", "--frames", "3",
                 "--tolerance", "0.1", "--json", str(clip)]) == 1
    assert not all(r["within"] for r in json.loads(capsys.readouterr().out)["images"])
    assert main(["check", "-c", str(other), "--target", "chessboard", "--planes", "rigid", "--frames", "3",
                 "--tolerance", "0.1", str(clip)]) == 1
    assert "OUT OF TOLERANCE" in capsys.readouterr().out
    assert main(["check", "-c", str(cam), "--frames", "0", str(clip)]) == 2
    assert "--frames must be at least 1" in capsys.readouterr().err


def test_a_file_without_video_is_refused(tmp_path):
    import av

    path = tmp_path / "sound.mp4"
    with av.open(str(path), "w") as out:
        a = out.add_stream("aac", rate=48000)
        frame = av.AudioFrame.from_ndarray(np.zeros((1, 1024), np.float32), format="fltp", layout="mono")
        frame.sample_rate = 48000
        for p in a.encode(frame):
            out.mux(p)
        for p in a.encode():
            out.mux(p)
    with pytest.raises(ValueError, match="sound.mp4: has no video stream"):
        calibrate_video(path)
