"""compcal video: frames and time stamps kept, planes corrected like correct_yuv420, audio copied
packet for packet, 10-bit kept, colour tags and rotation kept, truncated input handled."""
import os
import struct
import subprocess
import sys

import numpy as np
import pytest

av = pytest.importorskip("av", reason="PyAV is needed for video")

import compcal_gpu as cc  # noqa: E402
from compcal_gpu.cli import main  # noqa: E402
from compcal_gpu.models import MODELS  # noqa: E402
from compcal_gpu.video import VideoError, VideoOptions, correct_video  # noqa: E402

W, H = 96, 64


def calibration():
    m = MODELS["projective"]
    return cc.Calibration("projective", m.pack({"k": -1.5e-5, "xc": W / 2 + 1, "yc": H / 2, "a1": 0.01,
                                                 "a3": 1.2, "b3": -0.8, "c2": 1e-4}), (W, H))


def frame_rgb(i, w=W, h=H):
    y, x = np.mgrid[0:h, 0:w]
    return np.stack([127 + 100 * np.sin((x + 2 * i) / 6.0), 127 + 100 * np.cos(y / 5.0 + i / 4),
                     np.full((h, w), 40 + 4 * i)], axis=-1).astype(np.uint8)


def mux_frames(out, v, arrays, fmt="rgb24"):
    """Encode and mux ``arrays`` ((H, W, C) frames in ``fmt``) as stream ``v``'s frames 0, 1, ...,
    converted to its pixel format, then flush the encoder."""
    for i, a in enumerate(arrays):
        f = av.VideoFrame.from_ndarray(a, format=fmt).reformat(format=v.pix_fmt)
        f.pts = i
        for p in v.encode(f):
            out.mux(p)
    for p in v.encode():
        out.mux(p)


def make_clip(path, n=30, pix_fmt="yuv420p", audio=True, rotation=0, full_range=False, fmt=None, codec="libx264",
              size=(W, H)):
    """A generated clip (and a sine audio track): the test input."""
    with av.open(str(path), "w", format=fmt) as out:
        v = out.add_stream(codec, rate=24)
        v.width, v.height, v.pix_fmt = size[0], size[1], pix_fmt
        v.codec_context.options = {"crf": "12"}
        if full_range:
            v.codec_context.color_range = 2
            v.codec_context.colorspace = 1  # BT.709
        if rotation:
            v.set_display_rotation(rotation)
        a = None
        if audio:
            a = out.add_stream("aac", rate=48000)
            a.layout = "mono"
        for i in range(n):
            f = av.VideoFrame.from_ndarray(frame_rgb(i, *size), format="rgb24").reformat(format=pix_fmt)
            if full_range:
                f.color_range = 2
            f.pts = i
            for p in v.encode(f):
                out.mux(p)
        for p in v.encode():
            out.mux(p)
        if a is not None:
            for k in range(0, 48000 * n // 24, 1024):
                af = av.AudioFrame.from_ndarray(np.sin(np.arange(k, k + 1024, dtype=np.float32)[None] / 9.0) * 0.3,
                                                format="fltp", layout="mono")
                af.sample_rate, af.pts = 48000, k
                for p in a.encode(af):
                    out.mux(p)
            for p in a.encode():
                out.mux(p)


def video_frames(path, fmt=None):
    with av.open(str(path)) as c:
        return [(f.pts, f.to_ndarray(format=fmt) if fmt else f.to_ndarray()) for f in c.decode(video=0)]


def audio_packets(path):
    with av.open(str(path)) as c:
        return [(p.pts, p.dts, bytes(p)) for p in c.demux(c.streams.audio[0]) if p.dts is not None]


def psnr(a, b):
    mse = np.mean((a.astype(float) - b.astype(float)) ** 2)
    return 10 * np.log10(255.0 ** 2 / max(mse, 1e-12))


def test_video_keeps_frames_timestamps_and_audio(tmp_path):
    src, dst = tmp_path / "in.mp4", tmp_path / "made" / "out.mp4"  # the output's folder is made
    make_clip(src)
    cal = calibration()
    cal.save(tmp_path / "c.json")
    assert main(["video", str(src), "-c", str(tmp_path / "c.json"), "-o", str(dst), "--device", "cpu",
                 "--crf", "10", "--quiet"]) == 0
    fin, fout = video_frames(src), video_frames(dst)
    assert [p for p, _ in fout] == [p for p, _ in fin] and len(fout) == 30
    assert audio_packets(dst) == audio_packets(src)
    with av.open(str(dst)) as c, av.open(str(src)) as d:
        assert c.streams.video[0].average_rate == d.streams.video[0].average_rate
        assert c.streams.video[0].codec_context.pix_fmt == "yuv420p"
    # the frames are the decoded input corrected as planes, up to the encoder's loss
    for (_, a), (_, b) in zip(fin, fout):
        want = cc.correct_yuv420(a, cal, device="cpu")
        assert a.shape == b.shape == (H * 3 // 2, W) and psnr(b, want) > 35
    assert not [f for f in os.listdir(dst.parent) if ".part" in f]
    (tmp_path / "plain").touch()  # the output has the mode open() gives a new file, not mkstemp's 0600
    assert os.stat(dst).st_mode & 0o777 == os.stat(tmp_path / "plain").st_mode & 0o777 != 0o600


SRT = "1\n00:00:00,000 --> 00:00:00,400\nfirst line\n\n2\n00:00:00,400 --> 00:00:01,100\nsecond line\n"


def with_subtitles(src, dst, tmp_path):
    """``src``'s streams and an SRT subtitle stream, packet for packet, into the Matroska file ``dst``."""
    srt = tmp_path / "subs.srt"
    srt.write_text(SRT)
    with av.open(str(src)) as a, av.open(str(srt)) as b, av.open(str(dst), "w") as out:
        to = [{s.index: out.add_stream_from_template(s) for s in c.streams} for c in (a, b)]
        for c, streams in zip((a, b), to):  # one pass over each input (a second demux would start at its end)
            for p in c.demux():
                if p.dts is not None:
                    p.stream = streams[p.stream.index]
                    out.mux(p)


def stream_packets(path, kind):
    with av.open(str(path)) as c:
        s = [t for t in c.streams if t.type == kind][0]
        return [(p.pts, p.duration, bytes(p)) for p in c.demux(s) if p.dts is not None]


def test_subtitle_and_audio_streams_are_copied_packet_for_packet(tmp_path, capsys):
    clip, src, dst = tmp_path / "clip.mp4", tmp_path / "in.mkv", tmp_path / "out.mkv"
    make_clip(clip, n=12)  # half a second of video; the subtitles run to 1.1 s
    with_subtitles(clip, src, tmp_path)
    subs, audio = stream_packets(src, "subtitle"), stream_packets(src, "audio")
    assert [b for _, _, b in subs] == [b"first line", b"second line"] and len(audio) > 10
    s = correct_video(src, dst, calibration(), VideoOptions(device="cpu"))
    # the frame count expected comes from the video stream's own duration tag (0.5 s, give or
    # take a frame), not the container's (1.1 s), so nothing is called truncated
    assert s.frames == 12 and abs(s.expected - 12) <= 1 and s.error is None and not s.dropped
    assert stream_packets(dst, "subtitle") == subs
    assert stream_packets(dst, "audio") == audio
    # MP4 cannot hold SRT: the audio is still copied, the subtitle stream is named as not copied
    cal_path = tmp_path / "c.json"
    calibration().save(cal_path)
    assert main(["video", str(src), "-c", str(cal_path), "-o", str(tmp_path / "out.mp4"), "--device", "cpu",
                 "--quiet"]) == 0
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "out.mp4: not copied: stream 2 (subtitle, srt)" in err, err
    assert stream_packets(tmp_path / "out.mp4", "audio")[-1][2] == audio[-1][2]


def test_a_second_video_stream_is_named_as_not_kept(tmp_path):
    src = tmp_path / "two.mkv"
    with av.open(str(src), "w") as out:
        vs = [out.add_stream("libx264", rate=24) for _ in range(2)]
        for v in vs:
            v.width, v.height, v.pix_fmt = W, H, "yuv420p"
        for i in range(6):
            for v in vs:
                f = av.VideoFrame.from_ndarray(frame_rgb(i), format="rgb24").reformat(format="yuv420p")
                f.pts = i
                for p in v.encode(f):
                    out.mux(p)
        for v in vs:
            for p in v.encode():
                out.mux(p)
    s = correct_video(src, tmp_path / "out.mkv", calibration(), VideoOptions(device="cpu"))
    assert s.frames == 6 and s.error is None
    assert s.dropped == ["stream 1 (video, h264): only the first video stream is corrected and kept"]
    with av.open(str(tmp_path / "out.mkv")) as c:
        assert [t.type for t in c.streams] == ["video"]


def test_variable_frame_rate_is_not_called_truncated(tmp_path):
    # a phone-style clip: frames at irregular times (1 ms time base), 10 frames over 0.9 s at a
    # nominal 30 fps (duration x rate would expect 28): kept stamp for stamp, no error
    import fractions

    src, dst = tmp_path / "vfr.mkv", tmp_path / "vfr_out.mkv"
    with av.open(str(src), "w") as out:
        v = out.add_stream("libx264", rate=30)
        v.width, v.height, v.pix_fmt = W, H, "yuv420p"
        v.time_base = fractions.Fraction(1, 1000)
        for i, t in enumerate([0, 33, 50, 120, 121, 300, 301, 302, 500, 900]):
            f = av.VideoFrame.from_ndarray(frame_rgb(i), format="rgb24").reformat(format="yuv420p")
            f.pts, f.time_base = t, v.time_base
            for p in v.encode(f):
                out.mux(p)
        for p in v.encode():
            out.mux(p)
    s = correct_video(src, dst, calibration(), VideoOptions(device="cpu"))
    assert s.frames == 10 and s.error is None, s.error
    assert [p for p, _ in video_frames(dst)] == [p for p, _ in video_frames(src)]
    # cut short, the same clip is still reported as truncated (by time: 0.93 s declared)
    data = src.read_bytes()
    cut = tmp_path / "cut.mkv"
    cut.write_bytes(data[: len(data) * 8 // 10])
    s = correct_video(cut, tmp_path / "cut_out.mkv", calibration(), VideoOptions(device="cpu"))
    assert 0 < s.frames < 10 and s.error and "truncated" in s.error and "of 0.93 s" in s.error
    # cut before its first whole frame: a one-line error, no output
    cut.write_bytes(data[: len(data) * 3 // 10])
    with pytest.raises(VideoError, match="cut.mkv: corrupt or truncated video"):
        correct_video(cut, tmp_path / "cut_out2.mkv", calibration(), VideoOptions(device="cpu"))
    assert not (tmp_path / "cut_out2.mkv").exists()


def test_ten_bit_stays_ten_bit(tmp_path):
    src, dst = tmp_path / "in10.mkv", tmp_path / "out10.mkv"
    make_clip(src, n=8, pix_fmt="yuv420p10le", audio=False)
    s = correct_video(src, dst, calibration(), VideoOptions(device="cpu", crf=8))
    assert s.error is None and s.path == "yuv420" and s.pix_fmt == "yuv420p10le"
    a, b = video_frames(src), video_frames(dst)
    assert b[0][1].dtype == np.uint16 and b[0][1].max() > 255
    want = cc.correct_yuv420(a[3][1], calibration(), device="cpu", bit_depth=10)
    assert np.abs(b[3][1].astype(float) - want).mean() < 8  # 10-bit codes


def test_non_420_goes_through_rgb_and_keeps_its_format(tmp_path):
    src, dst = tmp_path / "in444.mkv", tmp_path / "out444.mkv"
    make_clip(src, n=6, pix_fmt="yuv444p", audio=False)
    s = correct_video(src, dst, calibration(), VideoOptions(device="cpu", crf=8))
    assert s.path == "rgb" and s.pix_fmt == "yuv444p"
    a, b = video_frames(src, "rgb24"), video_frames(dst, "rgb24")
    assert psnr(b[2][1], cc.correct(a[2][1], calibration(), device="cpu")) > 33


def test_rgb_h264_stays_rgb_and_a_failed_encoder_leaves_no_file(tmp_path):
    # libx264rgb's RGB stream: re-encoded by libx264rgb in RGB, not squeezed into yuv420p
    src, dst = tmp_path / "rgb.mkv", tmp_path / "rgb_out.mkv"
    make_clip(src, n=6, pix_fmt="rgb24", audio=False, codec="libx264rgb")
    s = correct_video(src, dst, calibration(), VideoOptions(device="cpu", crf=8))
    assert s.codec == "libx264rgb" and s.path == "rgb" and s.error is None
    a, b = video_frames(src, "rgb24"), video_frames(dst, "rgb24")
    assert psnr(b[2][1], cc.correct(a[2][1], calibration(), device="cpu")) > 33
    # an encoder that cannot open (crf out of range, past VideoOptions' own check): an error naming
    # the output, and no file
    bad = tmp_path / "bad.mkv"
    opts = VideoOptions(device="cpu")
    opts.crf = -5
    s = correct_video(src, bad, calibration(), opts)
    assert s.error.startswith(f"{bad}: encoding failed") and not s.written
    assert not bad.exists() and not [f for f in os.listdir(tmp_path) if ".part" in f]
    # a CRF that VP9 takes but x264 does not: refused before the work
    with pytest.raises(VideoError, match="--crf 55 is beyond libx264rgb's 0..51"):
        correct_video(src, bad, calibration(), VideoOptions(device="cpu", crf=55))
    assert not bad.exists() and not [f for f in os.listdir(tmp_path) if ".part" in f]


def test_colour_tags_and_rotation_are_kept(tmp_path):
    src, dst = tmp_path / "tag.mp4", tmp_path / "tag_out.mp4"
    make_clip(src, n=6, pix_fmt="yuv420p", audio=False, rotation=90, full_range=True)
    correct_video(src, dst, calibration(), VideoOptions(device="cpu"))
    with av.open(str(src)) as c, av.open(str(dst)) as d:
        fi, fo = next(c.decode(video=0)), next(d.decode(video=0))
        assert fi.rotation == 90 and fo.rotation == 90
        assert fo.color_range == fi.color_range == 2
        assert d.streams.video[0].codec_context.colorspace == c.streams.video[0].codec_context.colorspace


def test_truncated_input_keeps_the_frames_done_or_nothing_with_strict(tmp_path, capsys):
    full, cut = tmp_path / "full.mkv", tmp_path / "cut.mkv"
    make_clip(full, n=48, audio=False)
    data = full.read_bytes()
    cut.write_bytes(data[: len(data) * 6 // 10])
    calibration().save(tmp_path / "c.json")
    out = tmp_path / "o.mkv"
    rc = main(["video", str(cut), "-c", str(tmp_path / "c.json"), "-o", str(out), "--device", "cpu", "--quiet"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 1 and len(err) == 1 and "cut.mkv: truncated: " in err[0] and "of 2.00 s" in err[0]
    n_done = len(video_frames(out))  # a valid, playable file of the frames done
    assert 10 < n_done < 48
    strict = tmp_path / "s.mkv"
    assert main(["video", str(cut), "-c", str(tmp_path / "c.json"), "-o", str(strict), "--device", "cpu",
                 "--quiet", "--strict"]) == 1
    assert not strict.exists() and not [f for f in os.listdir(tmp_path) if ".part" in f]


def test_unreadable_or_mismatched_video_is_a_one_line_error(tmp_path, capsys):
    calibration().save(tmp_path / "c.json")
    (tmp_path / "junk.mp4").write_bytes(b"\x00" * 1000)
    assert main(["video", str(tmp_path / "junk.mp4"), "-c", str(tmp_path / "c.json"), "-o",
                 str(tmp_path / "o.mp4"), "--device", "cpu"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("compcal: error:") and "junk.mp4: not a readable video" in err
    m = MODELS["projective"]
    cc.Calibration("projective", m.identity((50.0, 40.0)), (100, 80)).save(tmp_path / "other.json")
    make_clip(tmp_path / "ok.mp4", n=3, audio=False)
    assert main(["video", str(tmp_path / "ok.mp4"), "-c", str(tmp_path / "other.json"), "-o",
                 str(tmp_path / "o.mp4"), "--device", "cpu"]) == 2
    assert "calibration is for 100x80" in capsys.readouterr().err
    assert not (tmp_path / "o.mp4").exists()
    # an existing output is not replaced without --overwrite
    (tmp_path / "keep.mp4").write_bytes(b"precious")
    assert main(["video", str(tmp_path / "ok.mp4"), "-c", str(tmp_path / "c.json"), "-o",
                 str(tmp_path / "keep.mp4"), "--device", "cpu"]) == 2
    assert (tmp_path / "keep.mp4").read_bytes() == b"precious"
    (tmp_path / "adir").mkdir()
    capsys.readouterr()
    assert main(["video", str(tmp_path / "ok.mp4"), "-c", str(tmp_path / "c.json"), "-o", str(tmp_path / "adir"),
                 "--device", "cpu", "--overwrite"]) == 2
    assert "adir: is a folder" in capsys.readouterr().err
    (tmp_path / "adir").rmdir()
    # an output whose container cannot take the video: one line naming it, no file left behind
    assert main(["video", str(tmp_path / "ok.mp4"), "-c", str(tmp_path / "c.json"), "-o",
                 str(tmp_path / "o.png"), "--device", "cpu"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "o.png: an image file, not a video container" in err, err
    # a still image given as the video (FFmpeg reads it as a stream of one frame)
    from compcal_gpu.images import write_image

    for name in ("still.png", "still.jpg"):
        write_image(tmp_path / name, frame_rgb(0))
        assert main(["video", str(tmp_path / name), "-c", str(tmp_path / "c.json"), "-o", str(tmp_path / "o.mp4"),
                     "--device", "cpu"]) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and f"{name}: a still image" in err and "compcal correct" in err, err
        os.unlink(tmp_path / name)
    assert sorted(os.listdir(tmp_path)) == ["c.json", "junk.mp4", "keep.mp4", "ok.mp4", "other.json"]


@pytest.mark.parametrize("fmt, layout, dtype", [("yuv420p", "i420", np.uint8), ("nv12", "nv12", np.uint8),
                                                ("yuv420p10le", "i420", np.uint16)])
def test_frame_planes_copy_like_to_ndarray(fmt, layout, dtype, rng):
    # 50 px wide: the planes' rows are padded (line_size > width), which the copy must skip
    from compcal_gpu.video import frame_into

    h, w = 36, 50
    top = 1024 if dtype == np.uint16 else 256
    arr = rng.integers(0, top, (h * 3 // 2, w)).astype(dtype)
    frame = av.VideoFrame.from_ndarray(arr, format=fmt)
    assert frame.planes[0].line_size > w * np.dtype(dtype).itemsize
    out = np.full_like(arr, 7)
    frame_into(frame, out, layout)
    np.testing.assert_array_equal(out, frame.to_ndarray(format=fmt))
    with pytest.raises(ValueError, match="contiguous"):
        frame_into(frame, np.empty((h * 3 // 2, w + 2), dtype)[:, :w], layout)
    # and back: frame_from packs the array into a new frame like from_ndarray
    from compcal_gpu.video import frame_from

    g = frame_from(arr, fmt, layout)
    assert (g.format.name, g.width, g.height) == (fmt, w, h)
    np.testing.assert_array_equal(g.to_ndarray(format=fmt), arr)
    with pytest.raises(ValueError, match="contiguous"):
        frame_from(np.empty((h * 3 // 2, w + 2), dtype)[:, :w], fmt, layout)


def test_gpu_decoder_falls_back_to_software_where_it_cannot_open(tmp_path):
    """decoder="gpu" without a CUDA driver (CI, or a stream NVDEC does not take): FFmpeg's software
    decoder, the same output as decoder="cpu", and the summary says which decoded."""
    from compcal_gpu.video import _hwaccel

    src = tmp_path / "in.mp4"
    make_clip(src, n=8, audio=False)
    cal = calibration()
    try:
        import warp as wp

        wp.init()
        cuda = wp.is_cuda_available()
    except Exception:  # noqa: BLE001
        cuda = False
    if cuda:
        pytest.skip("a CUDA device is present: the hwaccel may open here (measured in bench_pipeline instead)")
    assert _hwaccel(VideoOptions(decoder="gpu", device="cpu"), str(src), "yuv420p") == (None, None, None)
    assert _hwaccel(VideoOptions(decoder="auto", device="cpu"), str(src), "yuv420p") == (None, None, None)
    outs = {}
    for dec in ("gpu", "cpu"):  # lossless output (FFV1): the corrected frames themselves, compared exactly
        s = correct_video(src, tmp_path / f"{dec}.mkv", cal, VideoOptions(device="cpu", decoder=dec, codec="ffv1"))
        assert s.error is None and s.frames == 8 and s.decoder == "cpu"
        with av.open(str(tmp_path / f"{dec}.mkv")) as c:
            outs[dec] = [f.to_ndarray(format="yuv420p") for f in c.decode(c.streams.video[0])]
    assert len(outs["gpu"]) == 8
    for a, b in zip(outs["gpu"], outs["cpu"]):
        np.testing.assert_array_equal(a, b)


def test_decoder_option_is_validated():
    with pytest.raises(ValueError, match="decoder must be one of auto, gpu, cpu, got 'nvdec'"):
        VideoOptions(decoder="nvdec")
    for bad in (float("nan"), -5.0, 99.0):
        with pytest.raises(ValueError, match=r"crf must be 0..63 \(x264 and x265: 0..51\), got"):
            VideoOptions(crf=bad)
    with pytest.raises(ValueError, match="preset must be one of ultrafast, .*, got 'warp9'"):
        VideoOptions(preset="warp9")
    for name, bad in (("interp", "nearest"), ("border", "wrap"), ("what", "planar")):
        with pytest.raises(ValueError, match=f"{name} must be one of .*, got '{bad}'"):
            VideoOptions(**{name: bad})


@pytest.mark.parametrize("sig", ["SIGTERM", "SIGINT"])
def test_a_stopped_run_leaves_no_file(tmp_path, sig):
    """SIGTERM (kill, docker stop) or Ctrl-C mid-run: exit 143 / 130, no output and no temporary
    file (the encoder is not drained for an output that goes anyway)."""
    import signal
    import subprocess
    import sys

    from interruptible import compcal_command

    src, dst = tmp_path / "in.mp4", tmp_path / "out" / "out.mp4"
    w, h = 480, 320
    make_clip(src, n=120, audio=False, size=(w, h))
    m = MODELS["projective"]
    cc.Calibration("projective", m.pack({"k": -1e-7, "xc": w / 2, "yc": h / 2}), (w, h)).save(tmp_path / "c.json")
    cmd = compcal_command("video", src, "-c", tmp_path / "c.json", "-o", dst, "--device", "cpu")
    proc = subprocess.Popen(cmd, env=dict(os.environ, PYTHONPATH=os.pathsep.join(sys.path)),
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    seen = []
    for line in proc.stderr:  # until the first progress line: frames are being corrected and encoded
        seen.append(line)
        if line.startswith("video: "):
            break
    assert proc.poll() is None, ("the run ended before the signal", seen)
    proc.send_signal(getattr(signal, sig))
    err = "".join(seen) + proc.communicate(timeout=60)[1]
    assert proc.returncode == 128 + getattr(signal, sig), err
    assert ("terminated" if sig == "SIGTERM" else "interrupted") in err and "Traceback" not in err
    assert os.listdir(dst.parent) == []


def test_lossless_rgba_and_prores_keep_their_codec_alpha_and_depth(tmp_path, capsys):
    """A PNG-in-MOV master with alpha comes out PNG-in-MOV with alpha, every frame exactly
    ``correct()`` of the input's RGBA (alpha resampled with the colour); ProRes 4444 comes out
    ProRes (prores_ks) with its alpha, not H.264 4:2:0 (what any codec without an entry of ours
    became)."""
    cal = calibration()
    cal.save(tmp_path / "c.json")

    def rgba(i):
        a = np.dstack([frame_rgb(i), np.zeros((H, W), np.uint8)])
        a[..., 3] = np.clip(np.hypot(*np.mgrid[0:H, 0:W] - np.array([H / 2, W / 3])[:, None, None]) * 6, 0, 255)
        return a

    for name, codec, pix in (("m.mov", "png", "rgba"), ("p.mov", "prores_ks", "yuva444p10le")):
        src, dst = tmp_path / name, tmp_path / f"out_{name}"
        with av.open(str(src), "w") as out:
            v = out.add_stream(codec, rate=24)
            v.width, v.height, v.pix_fmt = W, H, pix
            for i in range(6):
                f = av.VideoFrame.from_ndarray(rgba(i), format="rgba").reformat(format=pix)
                f.pts = i
                for p in v.encode(f):
                    out.mux(p)
            for p in v.encode():
                out.mux(p)
        assert main(["video", str(src), "-c", str(tmp_path / "c.json"), "-o", str(dst), "--device", "cpu",
                     "--quiet"]) == 0
        with av.open(str(dst)) as c:
            assert c.streams.video[0].codec_context.name == ("png" if codec == "png" else "prores")
            got = [f.to_ndarray(format="rgba") for f in c.decode(video=0)]
        with av.open(str(src)) as c:
            want = [cc.correct(f.to_ndarray(format="rgba"), cal, device="cpu") for f in c.decode(video=0)]
        assert len(got) == len(want) == 6
        for g, w in zip(got, want):
            if codec == "png":
                np.testing.assert_array_equal(g, w)
            else:  # ProRes's own loss, the alpha plane included
                assert np.abs(g.astype(int) - w).max() <= 6 and np.abs(g[..., 3].astype(int) - w[..., 3]).mean() < 1
    # an encoder without alpha: said, not silent
    capsys.readouterr()
    assert main(["video", str(tmp_path / "m.mov"), "-c", str(tmp_path / "c.json"), "-o", str(tmp_path / "x.mp4"),
                 "--device", "cpu", "--quiet", "--codec", "libx264"]) == 0
    assert "not copied: the alpha channel of stream 0: libx264 takes no pixel format with alpha" in capsys.readouterr().err


def test_vp9_alpha_is_decoded_and_kept(tmp_path, capsys):
    """WebM VP9 with alpha (what browsers and motion-graphics tools export): FFmpeg's own VP9
    decoder drops the alpha plane, and the output came out without alpha, without a word. libvpx's
    decoder keeps it: the output is VP9 with alpha, its alpha ``correct()`` of the input's."""
    cal = calibration()
    cal.save(tmp_path / "c.json")
    src, dst = tmp_path / "a.webm", tmp_path / "out.webm"
    ramp = np.clip(np.hypot(*np.mgrid[0:H, 0:W] - np.array([H / 2, W / 3])[:, None, None]) * 6, 0, 255)
    with av.open(str(src), "w") as out:
        v = out.add_stream("libvpx-vp9", rate=24)
        v.width, v.height, v.pix_fmt = W, H, "yuva420p"
        v.codec_context.options = {"lossless": "1"}
        mux_frames(out, v, [np.dstack([frame_rgb(i), ramp.astype(np.uint8)]) for i in range(5)], "rgba")

    def alphas(path):  # libvpx's decoder: the independent reading of the alpha plane
        with av.open(str(path)) as c:
            s = c.streams.video[0]
            assert s.metadata.get("alpha_mode") == "1"
            dec = av.CodecContext.create("libvpx-vp9", "r")
            return [f.to_ndarray(format="rgba") for p in c.demux(s) for f in dec.decode(p)]

    assert main(["video", str(src), "-c", str(tmp_path / "c.json"), "-o", str(dst), "--device", "cpu",
                 "--quiet"]) == 0
    assert "alpha" not in capsys.readouterr().err
    got, want = alphas(dst), [cc.correct(a, cal, device="cpu") for a in alphas(src)]
    assert len(got) == len(want) == 5
    for g, w in zip(got, want):
        assert np.abs(g[..., 3].astype(int) - w[..., 3]).mean() < 2 and np.abs(g[..., 3].astype(int) - w[..., 3]).max() < 40
        assert np.abs(g[..., :3].astype(int) - w[..., :3]).mean() < 8  # (VP9 at its default CRF)


def test_hdr10_static_metadata_is_kept(tmp_path, capsys):
    """HEVC HDR10: the mastering display (primaries, white point, luminance) and the content light
    levels, which players tone-map by, were lost (new frames carry no side data); they reach
    libx265 from the first frame, so the output's frames carry the input's values; an encoder
    that cannot carry them is a warning line."""
    from av.sidedata.sidedata import Type

    cal = calibration()
    cal.save(tmp_path / "c.json")
    src = tmp_path / "hdr.mp4"
    with av.open(str(src), "w") as out:
        v = out.add_stream("libx265", rate=24)
        v.width, v.height, v.pix_fmt = W, H, "yuv420p10le"
        v.codec_context.options = {"x265-params": "log-level=error:colorprim=bt2020:transfer=smpte2084:"
                                   "colormatrix=bt2020nc:master-display=G(13250,34500)B(7500,3000)R(34000,16000)"
                                   "WP(15635,16450)L(10000000,50):max-cll=1000,400"}
        mux_frames(out, v, [frame_rgb(i) for i in range(4)])

    def hdr(path):
        with av.open(str(path)) as c:
            f = next(c.decode(video=0))
            return {k: bytes(f.side_data[k]) for k in (Type.MASTERING_DISPLAY_METADATA, Type.CONTENT_LIGHT_LEVEL)
                    if k in f.side_data}

    want = hdr(src)
    assert len(want) == 2 and struct.unpack("<2I", want[Type.CONTENT_LIGHT_LEVEL]) == (1000, 400)
    # the luminance pair as FFmpeg parsed it: min 0.005, max 1000 cd/m^2 (x265 takes 1/10000 units)
    lum = struct.unpack("<22i", want[Type.MASTERING_DISPLAY_METADATA])[16:20]
    assert lum[0] / lum[1] == pytest.approx(0.005) and lum[2] / lum[3] == pytest.approx(1000)
    assert main(["video", str(src), "-c", str(tmp_path / "c.json"), "-o", str(tmp_path / "o.mp4"), "--device",
                 "cpu", "--quiet"]) == 0
    assert hdr(tmp_path / "o.mp4") == want
    capsys.readouterr()
    assert main(["video", str(src), "-c", str(tmp_path / "c.json"), "-o", str(tmp_path / "o.mkv"), "--device",
                 "cpu", "--quiet", "--codec", "ffv1"]) == 0
    assert "HDR10 mastering-display / content-light metadata of stream 0: only libx265" in capsys.readouterr().err


def test_a_full_disk_is_one_line_naming_the_output(tmp_path, small_disk):
    # FFmpeg's write error named the temporary file ("[Errno 28] No space left on device:
    # '.../.out.mp4.x1y2.part.mp4'"); the line names the output, and nothing is left on the disk
    src = tmp_path / "in.mp4"
    w, h = 320, 240
    make_clip(src, n=48, audio=False, size=(w, h))
    m = MODELS["projective"]
    cc.Calibration("projective", m.pack({"k": -1e-6, "xc": w / 2, "yc": h / 2}), (w, h)).save(tmp_path / "c.json")
    disk = small_disk("16k")
    p = subprocess.run([sys.executable, "-m", "compcal_gpu.cli", "video", str(src), "-c", str(tmp_path / "c.json"),
                        "-o", str(disk / "out.mp4"), "--device", "cpu", "--quiet"], capture_output=True, text=True,
                       timeout=120)
    assert p.returncode == 2, p.stderr
    err = [ln for ln in p.stderr.splitlines() if ln.startswith("compcal: error: ")]
    assert err == [f"compcal: error: {disk / 'out.mp4'}: cannot write it (No space left on device); nothing was kept"]
    assert os.listdir(disk) == []


@pytest.mark.parametrize("ext", ["mkv", "mp4"])
def test_file_tags_chapters_and_stream_tags_are_kept(tmp_path, ext):
    """A file's title and comment, its chapters, and its streams' language tags and dispositions
    (default, commentary) were lost (the
    output carried the muxer's own tags alone), and an MP4 with chapters failed whole ("encoding
    failed ... Tag text incompatible", no output: its chapter text track was copied as a data
    stream); they are copied, chapters as chapters, less the tags the muxer writes itself."""
    import fractions

    src, dst = tmp_path / f"in.{ext}", tmp_path / f"out.{ext}"
    with av.open(str(src), "w") as out:
        v = out.add_stream("libx264", rate=24)
        v.width, v.height, v.pix_fmt = W, H, "yuv420p"
        v.metadata["language"] = "eng"
        a = out.add_stream("aac", rate=48000)
        a.layout = "mono"
        a.metadata["language"] = "fra"
        a.disposition = av.stream.Disposition.default | av.stream.Disposition.comment
        out.metadata.update({"title": "Plate 12", "comment": "camera B, conveyor 3"})
        tb = fractions.Fraction(1, 1000)
        out.set_chapters([{"id": 1, "start": 0, "end": 1000, "time_base": tb, "metadata": {"title": "setup"}},
                          {"id": 2, "start": 1000, "end": 2000, "time_base": tb, "metadata": {"title": "run"}}])
        mux_frames(out, v, [frame_rgb(i) for i in range(48)])
        for k in range(0, 96000, 1024):
            af = av.AudioFrame.from_ndarray(np.zeros((1, 1024), np.float32), format="fltp", layout="mono")
            af.sample_rate, af.pts = 48000, k
            for p in a.encode(af):
                out.mux(p)
        for p in a.encode():
            out.mux(p)
    calibration().save(tmp_path / "c.json")
    assert main(["video", str(src), "-c", str(tmp_path / "c.json"), "-o", str(dst), "--device", "cpu",
                 "--quiet"]) == 0

    def tags(path):
        with av.open(str(path)) as c:
            meta = {k.lower(): v for k, v in c.metadata.items() if k.lower() in ("title", "comment")}
            chapters = [(float(ch["start"] * ch["time_base"]), ch["metadata"].get("title")) for ch in c.chapters()]
            langs = [(s.metadata.get("language"), int(s.disposition)) for s in c.streams]
            encoder = {k.lower(): v for k, v in c.metadata.items()}.get("encoder")
        return meta, chapters, langs, encoder

    want, got = tags(src), tags(dst)
    assert want[0] == {"title": "Plate 12", "comment": "camera B, conveyor 3"} and len(want[1]) == 2
    assert ("fra", int(av.stream.Disposition.default | av.stream.Disposition.comment)) in want[2]
    assert got[:3] == want[:3]
    assert got[3] == want[3]  # (the output's own muxer: the same library version here)


def test_interlaced_input_is_warned_about(tmp_path, capsys):
    # an interlaced source is corrected frame by frame, fields together: said in one line
    calibration().save(tmp_path / "c.json")
    for interlaced in (True, False):
        src = tmp_path / f"i{int(interlaced)}.mp4"
        with av.open(str(src), "w") as out:
            v = out.add_stream("libx264", rate=25)
            v.width, v.height, v.pix_fmt = W, H, "yuv420p"
            if interlaced:
                v.codec_context.options = {"x264-params": "interlaced=1:tff=1"}
            mux_frames(out, v, [frame_rgb(i) for i in range(6)])
        capsys.readouterr()
        assert main(["video", str(src), "-c", str(tmp_path / "c.json"), "-o", str(tmp_path / f"o{int(interlaced)}.mp4"),
                     "--device", "cpu", "--quiet"]) == 0
        lines = [ln for ln in capsys.readouterr().err.splitlines() if "interlaced" in ln]
        assert len(lines) == int(interlaced)
        if interlaced:
            assert lines[0].startswith(f"compcal: warning: {src}: the video is interlaced") and "bwdif" in lines[0]


@pytest.mark.parametrize("out_ext", ["mov", "mkv"])
def test_quicktime_timecode_is_kept(tmp_path, out_ext):
    """A MOV with a timecode track (what pro cameras and recorders write) failed whole: its tmcd
    track was copied as a data stream, and the MOV muxer refused it when writing the index
    ("avg_frame_rate not set for tmcd track"), after every frame was encoded. The timecode now
    rides on the video stream's tag, from which the MOV muxer writes its own track."""
    src, dst = tmp_path / "tc.mov", tmp_path / f"out.{out_ext}"
    with av.open(str(src), "w") as out:
        v = out.add_stream("libx264", rate=24)
        v.width, v.height, v.pix_fmt = W, H, "yuv420p"
        v.metadata["timecode"] = "01:02:03:04"
        mux_frames(out, v, [frame_rgb(i) for i in range(24)])
    with av.open(str(src)) as c:
        assert [s.type for s in c.streams] == ["video", "data"]  # (the tmcd track)
    calibration().save(tmp_path / "c.json")
    assert main(["video", str(src), "-c", str(tmp_path / "c.json"), "-o", str(dst), "--device", "cpu",
                 "--quiet"]) == 0
    with av.open(str(dst)) as c:
        assert {k.lower(): v for k, v in c.streams.video[0].metadata.items()}.get("timecode") == "01:02:03:04"
        assert sum(1 for _ in c.decode(video=0)) == 24
        if out_ext == "mov":
            assert [s.metadata.get("timecode") for s in c.streams if s.type == "data"] == ["01:02:03:04"]


def test_a_container_without_the_inputs_codec(tmp_path, capsys):
    """H.264 into WebM or GIF was refused ("'webm' format does not support 'libx264'"): without
    --codec the container's own codec is taken, said in a warning line. An image name is not a
    video. And a muxer that fails only when the encoder is flushed (Ogg here: libvpx holds its
    frames back) hung the command for ever (the writer waited for a second end mark); it is one
    line naming the output, exit 1, nothing left."""
    src = tmp_path / "in.mp4"
    make_clip(src, n=12, audio=False)
    calibration().save(tmp_path / "c.json")
    for ext, codec in (("webm", "vp9"), ("gif", "gif")):
        capsys.readouterr()
        assert main(["video", str(src), "-c", str(tmp_path / "c.json"), "-o", str(tmp_path / f"o.{ext}"),
                     "--device", "cpu", "--quiet"]) == 0
        assert f"libx264 video does not go in a .{ext} file: encoded with" in capsys.readouterr().err
        with av.open(str(tmp_path / f"o.{ext}")) as c:
            assert c.streams.video[0].codec_context.name == codec and sum(1 for _ in c.decode(video=0)) == 12
    assert main(["video", str(src), "-c", str(tmp_path / "c.json"), "-o", str(tmp_path / "o.png"), "--device",
                 "cpu", "--quiet"]) == 2
    assert "o.png: an image file, not a video container" in capsys.readouterr().err
    p = subprocess.run([sys.executable, "-m", "compcal_gpu.cli", "video", str(src), "-c", str(tmp_path / "c.json"),
                        "-o", str(tmp_path / "o.ogv"), "--device", "cpu", "--quiet"], capture_output=True, text=True,
                       timeout=120)
    if p.returncode == 0:  # (an FFmpeg whose Ogg muxer takes the codec: nothing to hang on)
        return
    errs = [ln for ln in p.stderr.splitlines() if ln.startswith("compcal: error: ")]
    assert p.returncode == 1 and len(errs) == 1 and errs[0].startswith(f"compcal: error: {tmp_path / 'o.ogv'}: ")
    assert ".part" not in errs[0] and sorted(os.listdir(tmp_path)) == sorted(["c.json", "in.mp4", "o.webm", "o.gif"])


def test_odd_sized_420_goes_through_rgb(tmp_path):
    """4:2:0 of odd width and height (FFV1 and cropped streams carry it): the planes cannot be
    halved, so the frames go through RGB; lossless FFV1 out shows exactly that conversion."""
    w, h = 37, 23
    src, dst = tmp_path / "odd.mkv", tmp_path / "out.mkv"
    make_clip(src, n=4, audio=False, codec="ffv1", size=(w, h))
    m = MODELS["projective"]
    cal = cc.Calibration("projective", m.pack({"k": -2e-4, "xc": w / 2, "yc": h / 2, "a3": 0.7}), (w, h))
    cal.save(tmp_path / "c.json")
    assert main(["video", str(src), "-c", str(tmp_path / "c.json"), "-o", str(dst), "--device", "cpu",
                 "--quiet"]) == 0
    with av.open(str(dst)) as c:
        assert c.streams.video[0].codec_context.pix_fmt == "yuv420p"
        got = [f.to_ndarray(format="rgb24") for f in c.decode(video=0)]  # (PyAV gives no odd 4:2:0 planes)
    with av.open(str(src)) as c:
        want = [av.VideoFrame.from_ndarray(cc.correct(f.to_ndarray(format="rgb24"), cal, device="cpu"),
                                           format="rgb24").reformat(format="yuv420p").to_ndarray(format="rgb24")
                for f in c.decode(video=0)]
    assert len(got) == len(want) == 4
    for g, wnt in zip(got, want):
        np.testing.assert_array_equal(g, wnt)


def test_damage_the_decoder_conceals_is_reported(tmp_path, capsys):
    """Bit errors in the middle of an H.264 stream: FFmpeg conceals them and decodes every frame;
    that is reported as one line (exit 1, the frames kept; --strict: none), not left to FFmpeg's
    own log lines or passed as a clean run."""
    import random

    src, bad = tmp_path / "a.mp4", tmp_path / "b.mp4"
    make_clip(src, n=30, audio=False, size=(320, 240))
    d = bytearray(src.read_bytes())
    random.seed(0)
    for _ in range(40):
        d[random.randrange(len(d) // 3, 2 * len(d) // 3)] ^= 0x55
    bad.write_bytes(bytes(d))
    m = MODELS["projective"]
    cc.Calibration("projective", m.pack({"k": -1e-6, "xc": 160.0, "yc": 120.0}), (320, 240)).save(tmp_path / "c.json")
    args = ["-c", str(tmp_path / "c.json"), "--device", "cpu", "--quiet"]
    capsys.readouterr()
    assert main(["video", str(src), "-o", str(tmp_path / "oa.mp4")] + args) == 0
    assert capsys.readouterr().err == ""
    assert main(["video", str(bad), "-o", str(tmp_path / "ob.mp4")] + args) == 1
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "b.mp4: corrupt input: FFmpeg reported" in err and "concealed" in err, err
    assert len(video_frames(tmp_path / "ob.mp4")) == 30
    assert main(["video", str(bad), "-o", str(tmp_path / "oc.mp4"), "--strict"] + args) == 1
    assert not (tmp_path / "oc.mp4").exists()
