"""compcal correct: tree mirroring, formats, metadata, safety, bad files, resume after kill -9."""
import hashlib
import json
import re
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

import compcal_gpu as cc
from compcal_gpu.batch import BatchOptions, PlanError, plan_jobs
from compcal_gpu.cli import main
from compcal_gpu.images import ImageError, read_image, write_image
from compcal_gpu.models import MODELS
from interruptible import compcal_command

W, H = 64, 48


def calibration(w=W, h=H):
    m = MODELS["projective"]
    return cc.Calibration("projective", m.pack({"k": -2e-5, "xc": w / 2 + 1, "yc": h / 2 - 1, "a1": 0.01,
                                                 "a3": 1.5, "b3": -0.7, "c1": 1e-4}), (w, h))


def smooth(rng, h, w, c, dtype):
    y, x = np.mgrid[0:h, 0:w]
    base = np.stack([np.sin(x / (5 + k) + k) * np.cos(y / (7 + k)) for k in range(c)], axis=-1)
    base = 0.5 + 0.4 * base + 0.05 * rng.standard_normal((h, w, c))
    if np.dtype(dtype).kind == "f":
        return base.astype(dtype)
    return np.clip(base * np.iinfo(dtype).max, 0, np.iinfo(dtype).max).astype(dtype)


def digest(folder):
    out = {}
    for root, _, files in os.walk(folder):
        for f in files:
            p = os.path.join(root, f)
            out[os.path.relpath(p, folder)] = (hashlib.sha256(open(p, "rb").read()).hexdigest(), os.path.getmtime(p))
    return out


@pytest.fixture
def tree(tmp_path, rng):
    """An input tree of several formats, depths and channel counts, plus a calibration file."""
    return make_tree(tmp_path, rng)


def make_tree(tmp_path, rng):
    """The :func:`tree` fixture's files: (input folder, calibration file, {name: (channels, dtype)})."""
    src = tmp_path / "in"
    (src / "sub" / "deep").mkdir(parents=True)
    files = {"a.png": (3, np.uint8), "sub/b.tif": (1, np.uint16), "sub/deep/c.exr": (4, np.float16),
             "sub/d.tif": (3, np.float32), "e.jpg": (3, np.uint8)}
    for name, (c, dt) in files.items():
        write_image(src / name, smooth(rng, H, W, c, dt))
    (src / "notes.txt").write_text("not an image")
    cal_path = tmp_path / "calib.json"
    calibration().save(cal_path)
    return src, cal_path, files


def run_cli(*args):
    return main([str(a) for a in args])


def test_correct_mirrors_the_tree_with_formats_and_depths(tree, tmp_path, capsys):
    src, cal_path, files = tree
    before = digest(src)
    out = tmp_path / "out"
    assert run_cli("correct", src, "-c", cal_path, "-o", out, "--device", "cpu", "--quiet",
                   "--summary", tmp_path / "s.json") == 0
    got = sorted(os.path.relpath(os.path.join(r, f), out) for r, _, fs in os.walk(out) for f in fs)
    assert got == sorted(files)
    cal = calibration()
    for name, (c, dt) in files.items():
        a, b = read_image(src / name), read_image(out / name)
        assert b.pixels.dtype == np.dtype(dt) and b.pixels.shape == (H, W, c)
        assert str(b.spec.format) == str(a.spec.format)
        want = cc.correct(a.pixels, cal, device="cpu")
        if name.endswith(".jpg"):  # re-encoded: JPEG's own loss only
            assert np.abs(b.pixels.astype(float) - want).mean() < 3.0
        else:
            np.testing.assert_array_equal(b.pixels, want)
    assert digest(src) == before  # inputs untouched
    summary = json.loads((tmp_path / "s.json").read_text())
    assert summary["done"] == len(files) and summary["failed"] == [] and summary["total"] == len(files)


def icc_profile() -> np.ndarray:
    """(132,) uint8: an ICC profile with a well-formed header (size, class, colour space,
    'acsp') and no tags. OpenImageIO 3.2.3 drops a JPEG's profile that lacks such a header."""
    b = bytearray(132)
    b[0:4] = (132).to_bytes(4, "big")
    b[8:12] = bytes([4, 0x40, 0, 0])  # version 4.4
    b[12:24] = b"mntrRGB XYZ "
    b[36:40] = b"acsp"
    return np.frombuffer(bytes(b), np.uint8)


def test_metadata_is_kept(tmp_path, rng):
    import OpenImageIO as oiio

    spec = oiio.ImageSpec(W, H, 3, "uint16")
    spec.attribute("Orientation", 6)
    spec.attribute("Make", "Acme")
    spec.attribute("ImageDescription", "line 7")
    icc = icc_profile()
    spec.attribute("ICCProfile", oiio.TypeDesc(f"uint8[{icc.size}]"), icc)
    (tmp_path / "in").mkdir()
    write_image(tmp_path / "in" / "m.tif", smooth(rng, H, W, 3, np.uint16), spec)
    calibration().save(tmp_path / "c.json")
    assert run_cli("correct", tmp_path / "in", "-c", tmp_path / "c.json", "-o", tmp_path / "out", "--device", "cpu",
                   "--quiet") == 0
    s = read_image(tmp_path / "out" / "m.tif").spec
    assert s.get_int_attribute("Orientation") == 6  # stored pixels corrected, the tag kept
    assert s.get_string_attribute("Make") == "Acme" and s.get_string_attribute("ImageDescription") == "line 7"
    np.testing.assert_array_equal(np.asarray(s.getattribute("ICCProfile"), np.uint8), icc)
    assert run_cli("correct", tmp_path / "in", "-c", tmp_path / "c.json", "-o", tmp_path / "bare", "--device", "cpu",
                   "--quiet", "--no-metadata") == 0
    assert read_image(tmp_path / "bare" / "m.tif").spec.get_string_attribute("Make") == ""


@pytest.mark.parametrize("codecs", ["cpu", "gpu"])
def test_unassociated_alpha_is_resampled_as_stored(tmp_path, rng, codecs):
    """PNG, TGA and TIFF with unassociated alpha: colour values go through as stored. OpenImageIO's
    default premultiplies on reading and divides on writing, which changed semi-transparent colours
    by up to 124 code values in 8-bit PNG even under the identity map."""
    import cv2
    import OpenImageIO as oiio

    src, out = tmp_path / "in", tmp_path / "out"
    src.mkdir()
    stored = {}
    for name, dt in (("a.png", np.uint8), ("b.png", np.uint16), ("c.tga", np.uint8), ("d.tif", np.uint16)):
        a = rng.integers(0, np.iinfo(dt).max, (H, W, 4), dtype=dt)
        a[..., 3] = rng.integers(1, 40, (H, W))  # nearly transparent everywhere
        spec = oiio.ImageSpec(W, H, 4, oiio.TypeDesc(np.dtype(dt).name))
        spec.attribute("oiio:UnassociatedAlpha", 1)  # the array is colour as stored, not premultiplied
        o = oiio.ImageOutput.create(str(src / name))
        assert o.open(str(src / name), spec) and o.write_image(a) and o.close()
        stored[name] = a
    for i, (name, a) in enumerate(stored.items()):  # OpenCV's reading is the independent check
        if name.endswith(".png"):
            np.testing.assert_array_equal(cv2.imread(str(src / name), cv2.IMREAD_UNCHANGED)[..., [2, 1, 0, 3]], a)
    cal = cc.Calibration("projective", MODELS["projective"].identity((W / 2, H / 2)), (W, H))
    cal.save(tmp_path / "id.json")
    calibration().save(tmp_path / "c.json")
    for c, folder in (("id.json", out / "id"), ("c.json", out / "c")):
        assert main(["correct", str(src), "-c", str(tmp_path / c), "-o", str(folder), "--device", "cpu",
                     "--codecs", codecs, "--quiet"]) == 0
    for name, a in stored.items():
        np.testing.assert_array_equal(read_image(out / "id" / name).pixels, a, err_msg=name)
        np.testing.assert_array_equal(read_image(out / "c" / name).pixels, cc.correct(a, calibration(), device="cpu"))
        if name.endswith(".png"):
            got = cv2.imread(str(out / "id" / name), cv2.IMREAD_UNCHANGED)[..., [2, 1, 0, 3]]
            np.testing.assert_array_equal(got, a, err_msg=name)


def test_bad_files_are_reported_and_the_batch_goes_on(tree, tmp_path, capsys):
    src, cal_path, files = tree
    (src / "corrupt.jpg").write_bytes(b"\xff\xd8\xff\xe0 this is not a jpeg")
    good = (src / "a.png").read_bytes()
    (src / "sub" / "truncated.png").write_bytes(good[: len(good) // 2])
    jpeg = (src / "e.jpg").read_bytes()
    (src / "cut.jpg").write_bytes(jpeg[: len(jpeg) * 2 // 3])  # header whole, scan cut short
    (src / "stub.jpg").write_bytes(jpeg[: jpeg.index(b"\xff\xda") + 60])  # little past the scan's start
    import cv2

    ok, prog = cv2.imencode(".jpg", smooth(np.random.default_rng(5), H, W, 3, np.uint8),
                            [cv2.IMWRITE_JPEG_PROGRESSIVE, 1])
    (src / "prog_cut.jpg").write_bytes(prog.tobytes()[: prog.size // 2])  # libjpeg only warns for this one
    write_image(src / "wrong_size.png", np.zeros((H + 2, W, 3), np.uint8))
    rc = run_cli("correct", src, "-c", cal_path, "-o", tmp_path / "out", "--device", "cpu", "--quiet",
                 "--summary", tmp_path / "reports" / "s.json")  # its folder made
    assert rc == 1
    err = capsys.readouterr().err
    summary = json.loads((tmp_path / "reports" / "s.json").read_text())
    failed = {os.path.basename(f["file"]): f["error"] for f in summary["failed"]}
    assert set(failed) == {"corrupt.jpg", "truncated.png", "cut.jpg", "stub.jpg", "prog_cut.jpg",
                           "wrong_size.png"}
    assert "calibration is for 64x48" in failed["wrong_size.png"]
    for name, msg in failed.items():
        assert name in msg and "\n" not in msg
        assert f"compcal: error: {msg}" in err
    assert summary["done"] == len(files)
    assert not (tmp_path / "out" / "corrupt.jpg").exists() and not (tmp_path / "out" / "sub" / "truncated.png").exists()


@pytest.mark.parametrize("procs", [1, 2])
def test_bad_png_gives_our_line_alone_on_stderr(tree, tmp_path, procs):
    # libpng printed "libpng error: IDAT: CRC error" from C before the command's own line, which
    # says the same; the command's stderr is its own lines alone (the progress lines and the errors),
    # from worker processes too (each filters its own), and the command ends when its work does
    # (with workers, multiprocessing's resource tracker had held the filter's pipe open: 5 s more)
    src, cal_path, files = tree
    good = bytearray((src / "a.png").read_bytes())
    good[len(good) // 2] ^= 0xFF  # a bit flip inside the pixel data: IDAT's CRC fails
    (src / "flip.png").write_bytes(bytes(good))
    (src / "junk.png").write_bytes(b"\x89PNG\r\n\x1a\n" + b"garbage" * 10)
    t0 = time.perf_counter()
    p = subprocess.run([sys.executable, "-m", "compcal_gpu.cli", "correct", str(src), "-c", str(cal_path), "-o",
                        str(tmp_path / "out"), "--device", "cpu", "--procs", str(procs)], capture_output=True, text=True)
    wall = time.perf_counter() - t0
    assert p.returncode == 1
    lines = [ln for ln in p.stderr.splitlines() if not ln.startswith("Warp CUDA warning")]
    assert not [ln for ln in lines if "libpng" in ln], p.stderr
    assert all(ln.startswith(("compcal: error: ", "correct: ")) for ln in lines[:-1]) and "2 failed" in lines[-1]
    assert sum(f"{src / 'flip.png'}: corrupt image data (PNG read error: IDAT: " in ln for ln in lines) == 1, p.stderr
    assert sum(f"{src / 'junk.png'}: not a readable image" in ln for ln in lines) == 1
    summary = re.search(r"; ([0-9.]+) s, [0-9.]+ files/s on cpu", lines[-1])
    assert summary and wall < float(summary.group(1)) + 4.5, (wall, lines[-1])  # no 5 s wait at the end


def test_library_lines_relay(tmp_path):
    # what C writes on descriptor 2 reaches stderr, less libpng's error copies; Python's writes too,
    # and descriptor 2 is the process's own again afterwards
    code = """if 1:
        import os, sys
        from compcal_gpu._stderr import LibraryLines
        with LibraryLines() as ll:
            assert ll.active
            os.write(2, b"libpng error: IDAT: CRC error\\nkept: a C line\\n")
            print("python line", file=sys.stderr)
            os.write(2, b"libpng warning: iCCP: known incorrect sRGB profile\\nno newline at the end")
        os.write(2, b"\\nafter\\n")
        with LibraryLines() as ll:
            pass
    """
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert p.returncode == 0, p.stderr
    assert sorted(p.stderr.splitlines()) == sorted(["kept: a C line", "python line",
                                                    "libpng warning: iCCP: known incorrect sRGB profile",
                                                    "no newline at the end", "after"])
    assert p.stderr.endswith("after\n")


def test_library_lines_leave_a_captured_stderr_alone(capsys):
    from compcal_gpu._stderr import LibraryLines

    with LibraryLines() as ll:
        assert not ll.active  # capsys set sys.stderr: nothing redirected
        print("seen", file=sys.stderr)
    assert capsys.readouterr().err == "seen\n"


def test_safety_rules(tree, tmp_path, capsys):
    src, cal_path, files = tree
    before = digest(src)
    # output inside the input folder: refused, nothing written
    assert run_cli("correct", src, "-c", cal_path, "-o", src / "out", "--device", "cpu") == 2
    assert "inside the input folder" in capsys.readouterr().err and not (src / "out").exists()
    # the folder of a single input file: refused too
    assert run_cli("correct", src / "a.png", "-c", cal_path, "-o", src, "--device", "cpu") == 2
    assert digest(src) == before
    out = tmp_path / "out"
    assert run_cli("correct", src, "-c", cal_path, "-o", out, "--device", "cpu", "--quiet") == 0
    first = digest(out)
    # existing outputs need --overwrite or --resume
    assert run_cli("correct", src, "-c", cal_path, "-o", out, "--device", "cpu", "--quiet") == 2
    assert "exist already" in capsys.readouterr().err
    assert digest(out) == first
    # dry run writes nothing
    assert run_cli("correct", src, "-c", cal_path, "-o", tmp_path / "dry", "--dry-run") == 0
    assert not (tmp_path / "dry").exists() and "5 to correct" in capsys.readouterr().out
    # resume: all up to date; overwrite: rewritten
    assert run_cli("correct", src, "-c", cal_path, "-o", out, "--device", "cpu", "--resume",
                   "--summary", tmp_path / "r.json", "--quiet") == 0
    assert json.loads((tmp_path / "r.json").read_text())["skipped"] == len(files) and digest(out) == first
    os.utime(src / "a.png")  # a newer input is corrected again
    time.sleep(0.01)
    assert run_cli("correct", src, "-c", cal_path, "-o", out, "--device", "cpu", "--resume",
                   "--summary", tmp_path / "r.json", "--quiet") == 0
    assert json.loads((tmp_path / "r.json").read_text())["done"] == 1
    assert run_cli("correct", src, "-c", cal_path, "-o", out, "--device", "cpu", "--overwrite", "--quiet") == 0


def test_plan_rejects_collisions_and_missing_inputs(tmp_path):
    for d in ("x", "y"):
        (tmp_path / d).mkdir()
        write_image(tmp_path / d / "same.png", np.zeros((4, 4, 1), np.uint8))
    with pytest.raises(PlanError, match="two inputs map to this output"):
        plan_jobs([tmp_path / "x" / "same.png", tmp_path / "y" / "same.png"], tmp_path / "out")
    # one file named twice (the folder and a glob of it, or two spellings of its path): once
    jobs, _ = plan_jobs([tmp_path / "x", tmp_path / "x" / "same.png", str(tmp_path / "y" / ".." / "x" / "same.png")],
                        tmp_path / "out")
    assert [os.path.basename(j.dst) for j in jobs] == ["same.png"]
    with pytest.raises(PlanError, match="no such file or folder"):
        plan_jobs([tmp_path / "nope"], tmp_path / "out")
    (tmp_path / "clip.mp4").write_bytes(b"\0" * 16)
    with pytest.raises(PlanError, match="clip.mp4: is a video; compcal video corrects it"):
        plan_jobs([tmp_path / "clip.mp4"], tmp_path / "out")
    (tmp_path / "empty").mkdir()
    with pytest.raises(PlanError, match="no image files"):
        plan_jobs([tmp_path / "empty"], tmp_path / "out")
    with pytest.raises(PlanError, match="exclude each other"):
        plan_jobs([tmp_path / "x"], tmp_path / "out", overwrite=True, resume=True)


def test_an_output_folder_that_is_a_file_is_refused_up_front(tree, tmp_path):
    src, cal_path, _ = tree
    (tmp_path / "taken").write_bytes(b"keep me")
    with pytest.raises(PlanError, match="taken: exists and is not a folder"):
        plan_jobs([str(src)], str(tmp_path / "taken"), str(cal_path))
    assert run_cli("correct", src, "-c", cal_path, "-o", tmp_path / "taken", "--device", "cpu", "--quiet") == 2
    assert (tmp_path / "taken").read_bytes() == b"keep me"


def test_bad_calibration_file_is_a_one_line_error(tree, tmp_path, capsys):
    src, cal_path, _ = tree
    text = re.sub(r'"k": [^,}]+', '"k": NaN', cal_path.read_text(), count=1)
    assert "NaN" in text
    (tmp_path / "nan.json").write_text(text)
    assert run_cli("correct", src, "-c", tmp_path / "nan.json", "-o", tmp_path / "out") == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("compcal: error:") and "nan.json" in err and len(err.splitlines()) == 1
    assert not (tmp_path / "out").exists()


def test_more_than_four_channels_in_chunks(tmp_path, rng):
    img = smooth(rng, H, W, 6, np.float32)
    (tmp_path / "in").mkdir()
    write_image(tmp_path / "in" / "six.exr", img)
    calibration().save(tmp_path / "c.json")
    assert run_cli("correct", tmp_path / "in", "-c", tmp_path / "c.json", "-o", tmp_path / "out", "--device", "cpu",
                   "--quiet") == 0
    got = read_image(tmp_path / "out" / "six.exr").pixels
    cal = calibration()
    want = np.concatenate([cc.correct(img[..., :4], cal, device="cpu"), cc.correct(img[..., 4:], cal, device="cpu")],
                          axis=-1)
    np.testing.assert_array_equal(got, want)


def test_exr_with_channels_of_two_types_and_windowed_exr(tmp_path, rng):
    """An EXR of half RGBA and a float Z (VFX renders): every channel is corrected in float32 and
    written back in its own type (Z exact against correct() of the float, RGBA that rounded to
    half once). An EXR whose data window is not its display window (overscan) is refused by
    name: writing its data window as the frame would lose the frame's geometry."""
    import OpenImageIO as oiio

    src = tmp_path / "in"
    src.mkdir()
    a = smooth(rng, H, W, 5, np.float32)
    a[..., 4] = a[..., 4] * 1000.0  # depth, beyond half's precision
    spec = oiio.ImageSpec(W, H, 5, "half")
    spec.channelnames = ("R", "G", "B", "A", "Z")
    spec.channelformats = (oiio.TypeDesc("half"),) * 4 + (oiio.TypeDesc("float"),)
    o = oiio.ImageOutput.create(str(src / "mixed.exr"))
    assert o.open(str(src / "mixed.exr"), spec) and o.write_image(a) and o.close()
    win = oiio.ImageSpec(W + 4, H + 4, 3, "half")
    win.x = win.y = -2
    win.full_x, win.full_y, win.full_width, win.full_height = 0, 0, W, H
    o = oiio.ImageOutput.create(str(src / "overscan.exr"))
    assert o.open(str(src / "overscan.exr"), win) and o.write_image(np.zeros((H + 4, W + 4, 3), np.float16)) and o.close()
    calibration().save(tmp_path / "c.json")
    assert main(["correct", str(src), "-c", str(tmp_path / "c.json"), "-o", str(tmp_path / "out"), "--device", "cpu",
                 "--quiet", "--summary", str(tmp_path / "s.json")]) == 1
    failed = json.loads((tmp_path / "s.json").read_text())["failed"]
    assert len(failed) == 1 and "overscan.exr: its data window (68x52 at -2,-2) is not its display window" in \
        failed[0]["error"]
    inp = oiio.ImageInput.open(str(tmp_path / "out" / "mixed.exr"))
    assert [str(t) for t in inp.spec().channelformats] == ["half"] * 4 + ["float"]
    got = inp.read_image(oiio.FLOAT)
    inp.close()
    stored = a.copy()
    stored[..., :4] = stored[..., :4].astype(np.float16)  # what the input file holds
    cal = calibration()
    want = np.concatenate([cc.correct(stored[..., :4], cal, device="cpu"), cc.correct(stored[..., 4:], cal, device="cpu")], -1)
    np.testing.assert_array_equal(got[..., 4], want[..., 4])
    np.testing.assert_array_equal(got[..., :4], want[..., :4].astype(np.float16).astype(np.float32))


def test_images_in_flight_are_bounded_by_memory(tmp_path, rng, monkeypatch):
    """With ``memory`` for 16 images' worth (in_flight_cap), no more than that are decoded and not
    yet written at any time, though the defaults would hold about 40 on this many threads (a folder of
    100-megapixel photos held tens of gigabytes); every output is still right. Spies around the
    real _decode and _encode count the images alive."""
    import threading

    import compcal_gpu.batch as B

    src = tmp_path / "in"
    src.mkdir()
    for i in range(48):
        write_image(src / f"{i:02d}.tif", smooth(rng, H, W, 3, np.uint8))
    calibration().save(tmp_path / "c.json")
    jobs, _ = plan_jobs([str(src)], str(tmp_path / "out"), str(tmp_path / "c.json"))
    lock, live, peak = threading.Lock(), [0], [0]
    real_decode, real_encode = B._decode, B._encode

    def decode(*a, **k):
        out = real_decode(*a, **k)
        with lock:
            live[0] += 1
            peak[0] = max(peak[0], live[0])
        return out

    def encode(*a, **k):
        out = real_encode(*a, **k)
        with lock:
            live[0] -= 1
        return out

    monkeypatch.setattr(B, "_decode", decode)
    monkeypatch.setattr(B, "_encode", encode)
    cap = B.in_flight_cap((W, H), 16 * 4 * W * H)
    assert cap == 16
    s = B.correct_files(calibration(), jobs, BatchOptions(device="cpu", codecs="cpu", batch=8, jobs=4,
                                                          memory=16 * 4 * W * H))
    assert s.done == 48 and not s.failed
    assert 2 <= peak[0] <= cap, peak[0]
    cal = calibration()
    for f in ("00.tif", "47.tif"):
        np.testing.assert_array_equal(read_image(tmp_path / "out" / f).pixels,
                                      cc.correct(read_image(src / f).pixels, cal, device="cpu"))
    with pytest.raises(ValueError, match="memory must be a positive number of bytes, got 0"):
        BatchOptions(memory=0)


def test_read_image_errors_name_the_file(tmp_path):
    with pytest.raises(ImageError, match="no such file"):
        read_image(tmp_path / "missing.png")
    (tmp_path / "x.png").write_bytes(b"garbage")
    with pytest.raises(ImageError, match="x.png: not a readable image"):
        read_image(tmp_path / "x.png")


@pytest.mark.parametrize("sig", [signal.SIGKILL, signal.SIGTERM, signal.SIGINT])
def test_a_killed_run_leaves_no_partial_file_and_resume_completes(tmp_path, rng, sig):
    """kill -9: no partial file under a final name, and --resume completes the rest. SIGTERM
    (kill, docker stop) and Ctrl-C: the same, with exit 143 / 130 and no temporary file left."""
    src, out = tmp_path / "in", tmp_path / "out"
    src.mkdir()
    w, h = 320, 240
    n = 60
    for i in range(n):
        write_image(src / f"f{i:03d}.png", smooth(rng, h, w, 3, np.uint8))
    calibration(w, h).save(tmp_path / "c.json")
    # a temporary file of an earlier killed run, old enough to be cleaned up
    stale = out / ".f000.png.abcd1234.part.png"
    out.mkdir()
    stale.write_bytes(b"partial")
    os.utime(stale, (time.time() - 3600, time.time() - 3600))
    cmd = compcal_command("correct", src, "-c", tmp_path / "c.json", "-o", out, "--device", "cpu", "--batch", "1",
                          "--jobs", "1", "--quiet", "--resume")
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(sys.path))
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 120
    while time.time() < deadline and proc.poll() is None:
        if len([f for f in os.listdir(out) if not f.startswith(".")]) >= 3:
            break
        time.sleep(0.02)
    proc.send_signal(sig)
    proc.wait()
    finals = [f for f in os.listdir(out) if not f.startswith(".")]
    assert 0 < len(finals) < n, f"the run was not interrupted mid-way (exit {proc.returncode})"
    if sig != signal.SIGKILL:
        assert proc.returncode == 128 + sig
        assert [f for f in os.listdir(out) if f.startswith(".")] == []  # (the stale one went at the start)
    cal = calibration(w, h)
    for f in finals:  # every file under a final name is complete and right
        np.testing.assert_array_equal(read_image(out / f).pixels,
                                      cc.correct(read_image(src / f).pixels, cal, device="cpu"))
    assert run_cli("correct", src, "-c", tmp_path / "c.json", "-o", out, "--device", "cpu", "--resume", "--quiet",
                   "--summary", tmp_path / "s.json") == 0
    s = json.loads((tmp_path / "s.json").read_text())
    assert s["skipped"] >= len(finals) and s["done"] + s["skipped"] == n
    assert sorted(f for f in os.listdir(out) if not f.startswith(".")) == sorted(os.listdir(src))
    assert not stale.exists()


# -- the GPU codec path (nvImageCodec), run here with its CPU codecs -----------------------------
def _jpeg_with_metadata(path, pixels, subsampling="4:2:0"):
    import OpenImageIO as oiio

    spec = oiio.ImageSpec(pixels.shape[1], pixels.shape[0], 3, "uint8")
    spec.attribute("Orientation", 6)
    spec.attribute("Make", "Acme")
    spec.attribute("ImageDescription", "line 7")
    spec.attribute("ICCProfile", oiio.TypeDesc("uint8[132]"), icc_profile())
    spec.attribute("jpeg:subsampling", subsampling)
    write_image(path, pixels, spec)


def test_jpeg_segments_splice_keeps_the_inputs_metadata_byte_for_byte(tmp_path, rng):
    import cv2

    from compcal_gpu.jpeg_markers import app_segments, with_segments

    _jpeg_with_metadata(tmp_path / "a.jpg", smooth(rng, H, W, 3, np.uint8))
    src = (tmp_path / "a.jpg").read_bytes()
    segs = app_segments(src)
    assert [s[1] for s in segs][:1] == [0xE0] and any(s[1] == 0xE1 and s[4:10] == b"Exif\0\0" for s in segs)
    assert any(s[1] == 0xE2 and s[4:16] == b"ICC_PROFILE\0" for s in segs)
    # another encoder's stream (cv2's, with its own JFIF APP0) takes the input's segments instead
    ok, other = cv2.imencode(".jpg", smooth(rng, H, W, 3, np.uint8), [cv2.IMWRITE_JPEG_QUALITY, 90])
    other = other.tobytes()
    spliced = with_segments(other, segs)
    assert app_segments(spliced) == segs
    assert spliced.endswith(other[other.index(b"\xff\xda"):])  # the entropy-coded data untouched
    np.testing.assert_array_equal(cv2.imdecode(np.frombuffer(spliced, np.uint8), cv2.IMREAD_UNCHANGED),
                                  cv2.imdecode(np.frombuffer(other, np.uint8), cv2.IMREAD_UNCHANGED))
    s = read_image_spec(tmp_path, spliced)
    assert s.get_int_attribute("Orientation") == 6 and s.get_string_attribute("Make") == "Acme"
    with pytest.raises(ValueError, match="not a JPEG"):
        app_segments(b"\x89PNG....")
    with pytest.raises(ValueError, match="runs past the end|cut short"):
        app_segments(src[:30])


def read_image_spec(tmp_path, data):
    p = tmp_path / "probe.jpg"
    p.write_bytes(data)
    return read_image(p).spec


@pytest.mark.parametrize("host_encode,encoder", [(False, "nvimgcodec"), (True, "nvimgcodec"), (False, "warp")])
def test_gpu_codec_path_matches_the_host_path(tmp_path, rng, host_encode, encoder):
    # host_encode: the GPU codec path's split encode, here every image (two write threads keep up
    # to four host encodes in flight, more than the three images) by libjpeg-turbo through OpenCV;
    # encoder "warp": compcal's own JPEG encoder in Warp kernels
    pytest.importorskip("nvidia.nvimgcodec", reason="nvImageCodec is not installed (pip install .[nvimgcodec])")
    from compcal_gpu.batch import BatchOptions, correct_files
    from compcal_gpu.jpeg_markers import app_segments

    (tmp_path / "in").mkdir()
    imgs = {}
    for i, sub in enumerate(("4:2:0", "4:4:4", "4:2:0")):
        imgs[i] = smooth(rng, H, W, 3, np.uint8)
        _jpeg_with_metadata(tmp_path / "in" / f"{i}.jpg", imgs[i], sub)
    write_image(tmp_path / "in" / "grey.jpg", smooth(rng, H, W, 1, np.uint8))  # one channel: the host path
    (tmp_path / "in" / "bad.jpg").write_bytes((tmp_path / "in" / "0.jpg").read_bytes()[:-300] + b"\x00" * 10)
    cal = calibration()
    cal.save(tmp_path / "c.json")
    outs = {}
    for codecs in ("gpu", "cpu"):
        jobs, _ = plan_jobs([str(tmp_path / "in")], str(tmp_path / codecs), str(tmp_path / "c.json"))
        s = correct_files(cal, jobs, BatchOptions(device="cpu", codecs=codecs, batch=2, jobs=2, jpeg_batch=2,
                                                  host_encode=host_encode, jpeg_encoder=encoder))
        outs[codecs] = s
    g, c = outs["gpu"], outs["cpu"]
    assert g.done == 4 and c.done == 4, (g.failed, c.failed)
    assert g.host_encoded == (3 if host_encode else 0) and c.host_encoded == 0
    for r in (g, c):  # the truncated file fails in both, by name, on one line
        assert [os.path.basename(f["file"]) for f in r.failed] == ["bad.jpg"]
        assert "bad.jpg" in r.failed[0]["error"] and "\n" not in r.failed[0]["error"]
    for i, sub in enumerate(("4:2:0", "4:4:4", "4:2:0")):
        a = read_image(tmp_path / "gpu" / f"{i}.jpg")
        b = read_image(tmp_path / "cpu" / f"{i}.jpg")
        # two JPEG encoders (and decoders) of the same corrected pixels: a few code values apart
        # (ours rounds more of this noisy content's coefficients the other way than nvImageCodec:
        # 1.65 against about 1.3, each as close to the source as libjpeg, see the end)
        d = np.abs(a.pixels.astype(int) - b.pixels.astype(int))
        assert d.mean() < (2.0 if encoder == "warp" else 1.5) and np.percentile(d, 99) <= 12, (d.mean(), d.max())
        assert a.spec.get_int_attribute("Orientation") == 6 and a.spec.get_string_attribute("Make") == "Acme"
        assert a.spec.get_string_attribute("ImageDescription") == "line 7"
        np.testing.assert_array_equal(np.asarray(a.spec.getattribute("ICCProfile"), np.uint8), icc_profile())
        assert a.spec.get_string_attribute("jpeg:subsampling") == sub
        # the GPU codec path copies the input's application segments byte for byte (OpenImageIO
        # re-serialises them): so these files did take it
        assert app_segments((tmp_path / "gpu" / f"{i}.jpg").read_bytes()) == app_segments(
            (tmp_path / "in" / f"{i}.jpg").read_bytes())
    # the corrected content itself, against the correction of the decoded input (same decoder)
    # (4:4:4, quality 95: the re-encoding's loss), no worse than the host path's, and far below
    # the uncorrected input's distance
    src = read_image(tmp_path / "in" / "1.jpg").pixels
    ref = cc.correct(src, cal, device="cpu").astype(int)
    err = {k: np.abs(read_image(tmp_path / k / "1.jpg").pixels.astype(int) - ref).mean() for k in ("gpu", "cpu")}
    assert err["gpu"] <= 1.25 * err["cpu"] + 0.25, err
    assert err["gpu"] < 0.3 * np.abs(src.astype(int) - ref).mean(), err
    assert read_image(tmp_path / "gpu" / "grey.jpg").pixels.shape == (H, W, 1)
    assert not (tmp_path / "gpu" / "bad.jpg").exists()


def test_gpu_codec_path_reports_undecodable_files_and_goes_on(tmp_path, rng):
    pytest.importorskip("nvidia.nvimgcodec", reason="nvImageCodec is not installed (pip install .[nvimgcodec])")
    from compcal_gpu.batch import BatchOptions, correct_files

    (tmp_path / "in").mkdir()
    _jpeg_with_metadata(tmp_path / "in" / "ok.jpg", smooth(rng, H, W, 3, np.uint8))
    src = (tmp_path / "in" / "ok.jpg").read_bytes()
    sos = src.index(b"\xff\xda")
    (tmp_path / "in" / "garbage.jpg").write_bytes(src[:sos + 2] + b"\x00\x01" + rng.bytes(200))
    # cut short in its scan: the missing EOI sends it to OpenImageIO, which reports it (a decoder
    # may fill the rest in: libjpeg does, with only a warning)
    (tmp_path / "in" / "cut.jpg").write_bytes(src[: (sos + len(src)) // 2])
    # an FF byte of the scan turned into a marker: libjpeg in nvImageCodec conceals it and decodes
    # (the scan_damage check sends it to OpenImageIO, which reports it)
    mid = src.index(b"\xff\x00", sos + 20)
    (tmp_path / "in" / "damaged.jpg").write_bytes(src[:mid + 1] + b"\x54" + src[mid + 2:])
    cal = calibration()
    cal.save(tmp_path / "c.json")
    jobs, _ = plan_jobs([str(tmp_path / "in")], str(tmp_path / "out"), str(tmp_path / "c.json"))
    s = correct_files(cal, jobs, BatchOptions(device="cpu", codecs="gpu", batch=4, jobs=1))
    assert s.done == 1 and (tmp_path / "out" / "ok.jpg").exists()
    assert sorted(os.path.basename(f["file"]) for f in s.failed) == ["cut.jpg", "damaged.jpg", "garbage.jpg"]
    for f in s.failed:
        assert os.path.basename(f["file"]) in f["error"] and "\n" not in f["error"]
    assert sorted(os.listdir(tmp_path / "out")) == ["ok.jpg"]


def test_warp_encoder_hands_outgrown_images_to_nvimgcodec(tmp_path, rng, monkeypatch):
    """With the Warp encoder's slots too small for every image, nvImageCodec's encoder writes them:
    the same outputs as the nvImageCodec path, metadata and subsampling kept."""
    pytest.importorskip("nvidia.nvimgcodec", reason="nvImageCodec is not installed (pip install .[nvimgcodec])")
    from compcal_gpu import jpeg_encode
    from compcal_gpu.batch import BatchOptions, correct_files

    (tmp_path / "in").mkdir()
    for i, sub in enumerate(("4:2:0", "4:4:4")):
        _jpeg_with_metadata(tmp_path / "in" / f"{i}.jpg", smooth(rng, H, W, 3, np.uint8), sub)
    cal = calibration()
    cal.save(tmp_path / "c.json")
    monkeypatch.setattr(jpeg_encode, "SLOT_BYTES_PER_BLOCK", 1)
    for enc in ("warp", "nvimgcodec"):
        jobs, _ = plan_jobs([str(tmp_path / "in")], str(tmp_path / enc), str(tmp_path / "c.json"))
        s = correct_files(cal, jobs, BatchOptions(device="cpu", codecs="gpu", jpeg_batch=2, jobs=1,
                                                  jpeg_encoder=enc))
        assert s.done == 2 and not s.failed, s.failed
    for i, sub in enumerate(("4:2:0", "4:4:4")):
        a, b = (read_image(tmp_path / enc / f"{i}.jpg") for enc in ("warp", "nvimgcodec"))
        np.testing.assert_array_equal(a.pixels, b.pixels)
        assert a.spec.get_string_attribute("jpeg:subsampling") == sub
        assert a.spec.get_string_attribute("Make") == "Acme"


def test_host_share_keeps_its_target_in_flight():
    from compcal_gpu.gpu_jpeg import HostShare

    share = HostShare(4)
    assert share.take(5) == 4 and share.take(3) == 0
    share.done()
    share.done()
    assert share.take(3) == 2 and share.pending == 4 and share.taken == 6
    assert HostShare(0).take(10) == 0 and HostShare(-3).take(1) == 0


def test_codecs_option_is_validated():
    from compcal_gpu.batch import BatchOptions

    with pytest.raises(ValueError, match="codecs must be one of auto, gpu, cpu, got 'nv'"):
        BatchOptions(codecs="nv")
    with pytest.raises(ValueError, match="gpu_workers must be at least 1, got 0"):
        BatchOptions(gpu_workers=0)
    with pytest.raises(ValueError, match="jpeg_batch must be at least 1, got 0"):
        BatchOptions(jpeg_batch=0)
    with pytest.raises(ValueError, match="jpeg_encoder must be one of auto, nvimgcodec, warp, got 'nvjpeg'"):
        BatchOptions(jpeg_encoder="nvjpeg")
    with pytest.raises(ValueError, match=r"start_batches must be sizes of at least 1, got \(8, 0\)"):
        BatchOptions(start_batches=(8, 0))
    with pytest.raises(ValueError, match="fill must be finite, got nan"):
        BatchOptions(fill=float("nan"))
    for name, bad in (("interp", "nearest"), ("border", "wrap"), ("what", "planar"), ("mode", "zoom")):
        with pytest.raises(ValueError, match=f"{name} must be one of .*, got '{bad}'"):
            BatchOptions(**{name: bad})


def test_gpu_codec_path_over_a_device_list(tmp_path, rng):
    # the multi-device code path (the same device twice, as CI can run it) gives the same files
    pytest.importorskip("nvidia.nvimgcodec", reason="nvImageCodec is not installed (pip install .[nvimgcodec])")
    from compcal_gpu.batch import BatchOptions, correct_files

    (tmp_path / "in").mkdir()
    for i in range(6):
        _jpeg_with_metadata(tmp_path / "in" / f"{i}.jpg", smooth(rng, H, W, 3, np.uint8))
    cal = calibration()
    cal.save(tmp_path / "c.json")
    for name, devices in (("one", "cpu"), ("two", "cpu,cpu")):
        jobs, _ = plan_jobs([str(tmp_path / "in")], str(tmp_path / name), str(tmp_path / "c.json"))
        # (every image on one encoder: with the split, which one encodes an image depends on timing)
        s = correct_files(cal, jobs, BatchOptions(device=devices, codecs="gpu", jpeg_batch=2, jobs=2,
                                                  host_encode=False))
        assert s.done == 6 and not s.failed
    for i in range(6):
        assert (tmp_path / "one" / f"{i}.jpg").read_bytes() == (tmp_path / "two" / f"{i}.jpg").read_bytes()


@pytest.mark.parametrize("factor,name", [("444", "4:4:4"), ("422", "4:2:2"), ("420", "4:2:0"), ("440", "4:4:0"),
                                         ("411", "4:1:1")])
@pytest.mark.parametrize("progressive", [False, True])
def test_jpeg_frame_header(factor, name, progressive, rng):
    """The frame header read from the bytes against what libjpeg-turbo (OpenCV) was asked to write
    and what it decodes: size, components, precision, subsampling."""
    import cv2

    from compcal_gpu.jpeg_markers import app_segments, frame_header, read_header, subsampling_suffix

    assert getattr(cv2, "IMWRITE_JPEG_SAMPLING_FACTOR_" + subsampling_suffix(name)) == getattr(
        cv2, "IMWRITE_JPEG_SAMPLING_FACTOR_" + factor)
    img = rng.integers(0, 256, (37, 53, 3), dtype=np.uint8)
    ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_SAMPLING_FACTOR,
                                         getattr(cv2, "IMWRITE_JPEG_SAMPLING_FACTOR_" + factor),
                                         cv2.IMWRITE_JPEG_PROGRESSIVE, int(progressive)])
    head = frame_header(buf.tobytes())
    assert (head.width, head.height) == cv2.imdecode(buf, cv2.IMREAD_COLOR).shape[1::-1] == (53, 37)
    assert (head.components, head.precision, head.huffman_dct, head.subsampling) == (3, 8, True, name)
    assert read_header(buf.tobytes()) == (head, app_segments(buf.tobytes()))


def test_jpeg_frame_header_grey_and_broken(rng):
    import cv2

    from compcal_gpu.jpeg_markers import frame_header

    ok, buf = cv2.imencode(".jpg", rng.integers(0, 256, (20, 30), dtype=np.uint8))
    data = buf.tobytes()
    head = frame_header(data)
    assert (head.width, head.height, head.components, head.subsampling) == (30, 20, 1, None)
    sof = data.index(b"\xff\xc0")
    with pytest.raises(ValueError, match="cut short|runs past"):
        frame_header(data[:sof + 8])
    with pytest.raises(ValueError, match="no SOI"):
        frame_header(b"GIF89a" + data)
    no_sof = data[:sof] + data[sof + 2 + int.from_bytes(data[sof + 2:sof + 4], "big"):]
    with pytest.raises(ValueError, match="no frame header"):
        frame_header(no_sof)


def test_scan_damage_follows_the_marker_structure(rng):
    """scan_damage walks the scans: clean baseline, restart-marker and progressive streams (and
    data after EOI, as motion photos carry) pass; an FF byte turned into a marker, a restart
    marker out of order, a cut stream are named. OpenCV's encoder makes the streams."""
    import cv2

    from compcal_gpu.jpeg_markers import _segments, scan_damage

    img = smooth(rng, 96, 128, 3, np.uint8)
    streams = {name: cv2.imencode(".jpg", img, flags)[1].tobytes() for name, flags in (
        ("baseline", []), ("restarts", [cv2.IMWRITE_JPEG_RST_INTERVAL, 2]), ("progressive", [cv2.IMWRITE_JPEG_PROGRESSIVE, 1]))}

    def damage(data):
        return scan_damage(data, _segments(data)[1])

    for name, data in streams.items():
        assert damage(data) is None, name
        assert damage(data + b"\x00\x00ftypmp42" + rng.bytes(100)) is None, name
        assert damage(data[:-2]).startswith("cut short"), name
        assert damage(data[: len(data) * 2 // 3]).startswith("cut short"), name
    assert streams["progressive"].count(b"\xff\xda") > 2  # (several scans, tables between them)
    data = streams["baseline"]
    sos = _segments(data)[1]
    mid = data.index(b"\xff\x00", sos + 20)  # a stuffed FF in the scan becomes marker FF54
    assert damage(data[:mid + 1] + b"\x54" + data[mid + 2:]) == f"invalid marker FF54 at byte {mid}"
    data = streams["restarts"]
    r = data.index(b"\xff\xd1")
    assert "restart markers out of order" in damage(data[:r + 1] + b"\xd3" + data[r + 2:])
    assert "restart markers out of order" in damage(data[:r] + data[r + 2:])  # one lost


@pytest.mark.parametrize("codecs", ["cpu", "gpu"])
def test_outputs_are_flushed_to_disk_unless_no_sync(tmp_path, rng, monkeypatch, codecs):
    """Every output is fsync'd before its rename (a power cut leaves whole files or none); with
    --no-sync none is. A spy around the real os.fsync counts the calls."""
    (tmp_path / "in").mkdir()
    for i in range(3):
        write_image(tmp_path / "in" / f"{i}.tif", smooth(rng, H, W, 3, np.uint16))
    write_image(tmp_path / "in" / "p.png", smooth(rng, H, W, 3, np.uint8))
    calibration().save(tmp_path / "c.json")
    real, calls = os.fsync, []
    monkeypatch.setattr(os, "fsync", lambda fd: (calls.append(fd), real(fd))[1])
    for flag, want in (([], 4), (["--no-sync"], 0)):
        calls.clear()
        out = tmp_path / f"out{len(flag)}"
        assert main(["correct", str(tmp_path / "in"), "-c", str(tmp_path / "c.json"), "-o", str(out), "--device", "cpu",
                     "--codecs", codecs, "--quiet"] + flag) == 0
        assert len(calls) == want, (flag, len(calls))
        assert sorted(os.listdir(out)) == ["0.tif", "1.tif", "2.tif", "p.png"]


@pytest.mark.parametrize("codecs", ["cpu", "gpu"])
def test_outputs_get_a_plain_files_mode(tmp_path, rng, codecs):
    """Outputs are private (mkstemp's 0600) while written; finished, they have the mode open() gives
    a new file under the umask, as readable as the user's other files."""
    (tmp_path / "in").mkdir()
    write_image(tmp_path / "in" / "a.tif", smooth(rng, H, W, 3, np.uint8))
    write_image(tmp_path / "in" / "b.jpg", smooth(rng, H, W, 3, np.uint8))
    calibration().save(tmp_path / "c.json")
    (tmp_path / "plain").touch()  # what open() makes
    want = os.stat(tmp_path / "plain").st_mode & 0o777
    assert want != 0o600  # (the check means nothing under a umask of 077)
    assert main(["correct", str(tmp_path / "in"), "-c", str(tmp_path / "c.json"), "-o", str(tmp_path / "out"),
                 "--device", "cpu", "--codecs", codecs, "--quiet", "--summary", str(tmp_path / "s.json")]) == 0
    for p in (tmp_path / "out" / "a.tif", tmp_path / "out" / "b.jpg", tmp_path / "s.json"):
        assert os.stat(p).st_mode & 0o777 == want, (p, oct(os.stat(p).st_mode))


def test_first_gpu_codec_batches_are_smaller_and_change_no_output(tmp_path, rng, monkeypatch):
    """The GPU codec paths start with batches of start_batches (default START_BATCHES: the GPU and
    the writers start sooner), then take tiff_batch / jpeg_batch files; the outputs are the same
    bytes as with full batches from the start. A spy around the real TiffCodec.run records the
    batch sizes."""
    from compcal_gpu.batch import START_BATCHES, BatchOptions, correct_files
    from compcal_gpu.gpu_tiff import TiffCodec

    (tmp_path / "in").mkdir()
    import cv2

    for i in range(30):  # OpenCV writes LZW (the GPU path's codec)
        cv2.imwrite(str(tmp_path / "in" / f"{i:02d}.tif"), smooth(rng, 24, 32, 3, np.uint16))
    cal = calibration(32, 24)
    cal.save(tmp_path / "c.json")
    real, sizes = TiffCodec.run, []
    monkeypatch.setattr(TiffCodec, "run", lambda self, c, items, keep: (sizes.append(len(items)),
                                                                         real(self, c, items, keep))[1])
    assert START_BATCHES == (8, 16) and BatchOptions().start_batches == START_BATCHES
    for start in ((8, 16), ()):
        sizes.clear()
        jobs, _ = plan_jobs([str(tmp_path / "in")], str(tmp_path / f"out{len(start)}"), str(tmp_path / "c.json"))
        s = correct_files(cal, jobs, BatchOptions(device="cpu", codecs="gpu", tiff_batch=20, jobs=1, gpu_workers=1,
                                                  start_batches=start))
        assert s.done == 30 and not s.failed
        if start:  # reading order is submission order with one reader thread
            assert sizes == [8, 16, 6], sizes
        else:
            assert sizes == [20, 10], sizes
    for i in range(30):
        assert (tmp_path / "out2" / f"{i:02d}.tif").read_bytes() == (tmp_path / "out0" / f"{i:02d}.tif").read_bytes()


def test_a_multi_page_tiff_is_corrected_page_for_page(tmp_path, rng, capsys):
    import OpenImageIO as oiio

    src = tmp_path / "in"
    src.mkdir()

    def pages_file(path, shapes):
        specs = [oiio.ImageSpec(w, h, 3, "uint16") for w, h in shapes]
        for k, sp in enumerate(specs):
            sp.attribute("ImageDescription", f"page {k}")
        out = oiio.ImageOutput.create(path)
        assert out.open(path, specs)
        pix = []
        for k, (w, h) in enumerate(shapes):
            if k:
                assert out.open(path, specs[k], "AppendSubimage")
            pix.append(smooth(rng, h, w, 3, np.uint16))
            assert out.write_image(pix[-1])
        out.close()
        return pix

    pages = pages_file(str(src / "pages.tif"), [(W, H)] * 3)
    pages_file(str(src / "mixed.tif"), [(W, H), (W // 2, H)])  # pages unlike: reported
    with pytest.raises(ImageError, match="pages.tif: holds 3 images"):
        read_image(src / "pages.tif")  # one image asked for: it would lose the others
    assert len(read_image(src / "pages.tif", pages=True)) == 3
    cal_path = tmp_path / "c.json"
    cal = calibration()
    cal.save(cal_path)
    capsys.readouterr()
    for codecs in ("cpu", "gpu"):  # the GPU TIFF reader gives multi-image files to OpenImageIO
        assert run_cli("correct", src, "-c", cal_path, "-o", tmp_path / codecs, "--device", "cpu", "--quiet",
                       "--codecs", codecs, "--batch", "2") == 1
        err = capsys.readouterr().err
        assert "mixed.tif: image is 32x48, the calibration is for 64x48" in err and "1 failed" in err, err
        got = read_image(tmp_path / codecs / "pages.tif", pages=True)
        assert len(got) == 3  # every page, each corrected like a file of its own, its tags kept
        for k, (p, g) in enumerate(zip(pages, got)):
            np.testing.assert_array_equal(g.pixels, cc.correct(p, cal, device="cpu"))
            assert g.spec.get_string_attribute("ImageDescription") == f"page {k}"
        assert sorted(os.listdir(tmp_path / codecs)) == ["pages.tif"]


def _png_rows(path):
    """(zlib FLEVEL of the first IDAT, the filter type byte of every row, the decoded bytes) of a
    plain 8-bit PNG, read with struct and zlib alone (PNG spec 11.2.4, RFC 1950 2.2)."""
    import struct
    import zlib

    data = open(path, "rb").read()
    pos, idat, width, height, chans = 8, b"", 0, 0, 0
    while pos < len(data):
        n, kind = struct.unpack(">I4s", data[pos:pos + 8])
        body = data[pos + 8:pos + 8 + n]
        if kind == b"IHDR":
            width, height, depth, colour = struct.unpack(">IIBB", body[:10])
            chans = {0: 1, 2: 3, 4: 2, 6: 4}[colour] * depth // 8
        elif kind == b"IDAT":
            idat += body
        pos += 12 + n
    raw = zlib.decompress(idat)
    stride = 1 + width * chans
    return idat[1] >> 6, [raw[r * stride] for r in range(height)], raw


def test_png_level_reaches_the_file(tmp_path, rng):
    # the zlib level picks the stream's FLEVEL (0: levels 0-1, 1: 2-5, 2: 6, 3: 7-9) and levels
    # 0-3 filter every row with Sub (type 1); pixels are the same whatever the level
    img = (rng.random((40, 56, 3)) * 60 + np.arange(56)[None, :, None] * 3).astype(np.uint8)
    sizes = {}
    for level, flevel in ((1, 0), (3, 1), (6, 2), (9, 3)):
        p = tmp_path / f"l{level}.png"
        write_image(p, img, png_level=level)
        got, filters, _ = _png_rows(p)
        assert got == flevel
        if level <= 3:
            assert set(filters) == {1}
        else:
            assert set(filters) <= {0, 1, 2, 3, 4}
        np.testing.assert_array_equal(read_image(p).pixels, img)
        sizes[level] = p.stat().st_size
    assert sizes[9] < sizes[1]
    with pytest.raises(ValueError, match="png_level must be an integer 0..9, got 10"):
        write_image(tmp_path / "x.png", img, png_level=10)
    with pytest.raises(ValueError, match="png_level must be an integer 0..9, got -1"):
        BatchOptions(png_level=-1)


def test_png_level_of_a_folder_run(tmp_path, rng, monkeypatch):
    # the command line's --png-level is what the folder's PNGs are written with (default 1)
    src = tmp_path / "in"
    src.mkdir()
    img = (rng.random((48, 64, 3)) * 255).astype(np.uint8)
    write_image(src / "a.png", img, png_level=9)
    cal = tmp_path / "c.json"
    cc.Calibration("projective", MODELS["projective"].identity((32.0, 24.0)), (64, 48)).save(cal)
    for args, flevel in (([], 0), (["--png-level", "6"], 2)):
        out = tmp_path / f"out{flevel}"
        assert main(["correct", str(src), "-c", str(cal), "-o", str(out), "--device", "cpu", "--quiet", *args]) == 0
        assert _png_rows(out / "a.png")[0] == flevel
        np.testing.assert_array_equal(read_image(out / "a.png").pixels, img)


def _exif_with_thumbnail(thumb: bytes, order: str) -> bytes:
    """An EXIF APP1 segment built by hand (EXIF 2.3 / TIFF 6.0): IFD0 holding Make and linking
    IFD1, which locates ``thumb`` (JPEGInterchangeFormat, JPEGInterchangeFormatLength)."""
    import struct

    o = "<" if order == "II" else ">"
    make = b"TestCam\0"
    ifd0, ifd1 = 8, 8 + 2 + 12 + 4
    make_at = ifd1 + 2 + 24 + 4
    thumb_at = make_at + len(make)
    t = order.encode() + struct.pack(o + "HI", 42, ifd0)
    t += struct.pack(o + "H", 1) + struct.pack(o + "HHII", 0x010F, 2, len(make), make_at) + struct.pack(o + "I", ifd1)
    t += struct.pack(o + "H", 2) + struct.pack(o + "HHII", 0x0201, 4, 1, thumb_at)
    t += struct.pack(o + "HHII", 0x0202, 4, 1, len(thumb)) + struct.pack(o + "I", 0)
    body = b"Exif\0\0" + t + make + thumb
    return b"\xff\xe1" + struct.pack(">H", len(body) + 2) + body


@pytest.mark.parametrize("order", ["II", "MM"])
def test_exif_thumbnail_is_dropped_from_corrected_jpegs(tmp_path, rng, order):
    # the EXIF thumbnail is the uncorrected picture, which file browsers show for the file: the
    # host path (OpenImageIO) wrote none; the GPU path copied the input's APP1 as it was
    import cv2
    import OpenImageIO as oiio

    from compcal_gpu.jpeg_markers import app_segments, without_exif_thumbnail

    ok, thumb = cv2.imencode(".jpg", np.full((12, 16, 3), 200, np.uint8))
    seg = _exif_with_thumbnail(thumb.tobytes(), order)
    got = without_exif_thumbnail(seg)
    assert len(got) == len(seg) and thumb.tobytes() not in got and got[:seg.index(b"TestCam")] != seg[:seg.index(b"TestCam")]
    assert b"TestCam\0" in got  # IFD0's data where it was
    for other in (b"\xff\xe0\x00\x10JFIF\x00\x01\x01\x00\x00\x01\x00\x01\x00\x00", seg[:20], b"\xff\xfe\x00\x05abc"):
        assert without_exif_thumbnail(other) == other
    src = tmp_path / "in"
    src.mkdir()
    ok, data = cv2.imencode(".jpg", smooth(rng, H, W, 3, np.uint8))
    data = data.tobytes()
    (src / "a.jpg").write_bytes(data[:2] + seg + data[2:])
    inp = oiio.ImageInput.open(str(src / "a.jpg"))
    assert inp.spec().get_int_attribute("thumbnail_width") == 16  # OpenImageIO reads the hand-built EXIF
    inp.close()
    calibration().save(tmp_path / "c.json")
    from compcal_gpu.gpu_jpeg import available

    paths = ["cpu"] + (["gpu"] if available() else [])  # (nvImageCodec's path runs on the CPU device too)
    for codecs in paths:
        out = tmp_path / codecs
        assert run_cli("correct", src, "-c", tmp_path / "c.json", "-o", out, "--device", "cpu", "--codecs", codecs,
                       "--quiet") == 0
        inp = oiio.ImageInput.open(str(out / "a.jpg"))
        spec = inp.spec()
        assert spec.get_string_attribute("Make") == "TestCam", codecs
        assert spec.get_int_attribute("thumbnail_width") == 0, codecs
        inp.close()
        assert thumb.tobytes() not in (out / "a.jpg").read_bytes()
        if codecs == "gpu":
            assert [s[:4] for s in app_segments((out / "a.jpg").read_bytes())][0] == seg[:4]


def test_reserve_space_holds_the_free_space_of_the_file_system(tmp_path):
    # real statvfs of the test's folder: half the free space is held, so three quarters more
    # cannot be, until the first is let go; more than the disk has is refused by name
    from compcal_gpu._io import reserve_space

    st = os.statvfs(tmp_path)
    free = st.f_bavail * st.f_frsize
    with reserve_space(tmp_path / "a.png", free // 2):
        with pytest.raises(OSError, match=r"b.png: no space left on the device to write it") as e:
            with reserve_space(tmp_path / "b.png", free // 2 + free // 4):
                pass
        assert e.value.errno == 28
    with reserve_space(tmp_path / "b.png", free // 2 + free // 4):
        pass
    with pytest.raises(OSError, match="nothing was written"):
        with reserve_space(tmp_path / "c.tif", free + (10 << 30)):
            pass


@pytest.mark.parametrize("codecs", ["cpu", "gpu"])
def test_a_full_disk_fails_files_by_name_and_loses_nothing(tmp_path, rng, codecs, small_disk):
    # a disk that fills mid-run: libjpeg exited the process, libtiff crashed it (rc 139) and the PNG
    # writer reported success over truncated files under final names; now each file that does
    # not fit fails in one line naming it, the run goes on to its summary, and every file under a
    # final name is whole
    import cv2

    if codecs == "gpu":
        pytest.importorskip("nvidia.nvimgcodec", reason="nvImageCodec is not installed (pip install .[nvimgcodec])")
    src = tmp_path / "in"
    src.mkdir()
    w, h = 160, 120
    for i in range(12):
        a = (rng.random((h, w, 3)) * 255).astype(np.uint8)
        for ext in ("png", "jpg", "tif"):
            cv2.imwrite(str(src / f"{i:02d}.{ext}"), a)
    cal = calibration(w, h)
    cal.save(tmp_path / "c.json")
    full = small_disk("300k")
    p = subprocess.run([sys.executable, "-m", "compcal_gpu.cli", "correct", str(src), "-c", str(tmp_path / "c.json"),
                        "-o", str(full / "out"), "--device", "cpu", "--codecs", codecs, "--quiet"],
                       capture_output=True, text=True, timeout=300)
    assert p.returncode == 1, p.stderr
    errors = [ln for ln in p.stderr.splitlines() if ln.startswith("compcal: error: ")]
    written = sorted(os.listdir(full / "out"))
    assert errors and len(errors) + len(written) == 36, p.stderr
    assert all(f"{full / 'out'}/" in ln for ln in errors), errors
    assert not [f for f in written if f.startswith(".")]  # no temporary file left
    for name in written:
        got = read_image(full / "out" / name).pixels
        want = cc.correct(read_image(src / name).pixels, cal, device="cpu")
        if name.endswith(".jpg"):
            assert np.abs(got.astype(int) - want).mean() < 12  # (JPEG's own loss)
        else:
            np.testing.assert_array_equal(got, want)


def test_a_fifo_among_the_inputs_is_refused_by_name(tree, tmp_path, capsys):
    # a named pipe called like an image (a camera daemon's output, say) was "no such file"; given
    # by name it is refused before the run, inside a folder it fails alone and the rest goes on
    src, cal_path, files = tree
    os.mkfifo(src / "live.png")
    with pytest.raises(PlanError, match=r"live.png: is not a regular file or folder \(a FIFO"):
        plan_jobs([src / "live.png"], tmp_path / "out1")
    assert run_cli("correct", src, "-c", cal_path, "-o", tmp_path / "out", "--device", "cpu", "--quiet") == 1
    err = capsys.readouterr().err
    assert f"compcal: error: {src / 'live.png'}: is not a regular file (a FIFO, socket or device)" in err
    assert len(list((tmp_path / "out").rglob("*.*"))) == len(files)
    with pytest.raises(ImageError, match=r"in: is a folder, not an image"):
        read_image(src)


def _plain_tiff(path, img, order):
    """An uncompressed RGB 8-bit strip TIFF of ``img`` (H, W, 3) in byte order ``order`` ("<": II,
    ">": MM), written by hand (TIFF 6.0, section 2 and 8): OpenImageIO writes only its machine's order."""
    import struct

    h, w, _ = img.shape
    data = np.ascontiguousarray(img, np.uint8).tobytes()
    entries = [(256, 4, 1, w), (257, 4, 1, h), (258, 3, 3, None), (259, 3, 1, 1), (262, 3, 1, 2), (273, 4, 1, 8),
               (277, 3, 1, 3), (278, 4, 1, h), (279, 4, 1, len(data)), (271, 2, 4, None)]
    ifd_at = 8 + len(data)
    extra_at = ifd_at + 2 + 12 * len(entries) + 4
    ifd, extra = struct.pack(order + "H", len(entries)), b""
    for tag, typ, count, v in entries:
        if tag == 258:
            ifd += struct.pack(order + "HHII", tag, typ, count, extra_at + len(extra))
            extra += struct.pack(order + "HHH", 8, 8, 8) + b"\0\0"
        elif tag == 271:
            ifd += struct.pack(order + "HHI", tag, typ, count) + b"Cam\0"
        elif typ == 3:
            ifd += struct.pack(order + "HHIH", tag, typ, count, v) + b"\0\0"
        else:
            ifd += struct.pack(order + "HHII", tag, typ, count, v)
    ifd += b"\0\0\0\0"
    head = (b"II" if order == "<" else b"MM") + struct.pack(order + "HI", 42, ifd_at)
    path.write_bytes(head + data + ifd + extra)


def test_tiff_exif_is_kept(tmp_path, rng):
    # OpenImageIO's TIFF writer wrote only part of the EXIF IFD (ExposureTime and FNumber; no
    # ISOSpeedRatings, no UserComment) and said "failed TIFFWriteCustomDirectory()"; the input's
    # EXIF IFD now goes into the output whole, whatever the input's byte order
    import struct

    import cv2
    import OpenImageIO as oiio

    from compcal_gpu.tiff_file import add_exif, exif_entries

    src = tmp_path / "in"
    src.mkdir()
    img = smooth(rng, H, W, 3, np.uint8)
    for order, name in (("<", "ii.tif"), (">", "mm.tif")):
        _plain_tiff(src / name, img, order)
        exif = [(33434, 5, 1, struct.pack(order + "II", 1, 125)), (33437, 5, 1, struct.pack(order + "II", 28, 10)),
                (34855, 3, 1, struct.pack(order + "H", 800)), (37510, 7, 12, b"ASCII\0\0\0note")]
        assert add_exif(src / name, (order, exif))
        np.testing.assert_array_equal(cv2.imread(str(src / name))[..., ::-1], img)  # libtiff reads what we wrote
        assert exif_entries(src / name) == (order, exif)
    calibration().save(tmp_path / "c.json")
    assert run_cli("correct", src, "-c", tmp_path / "c.json", "-o", tmp_path / "out", "--device", "cpu", "--codecs",
                   "cpu", "--quiet") == 0
    for name in ("ii.tif", "mm.tif"):
        out = tmp_path / "out" / name
        inp = oiio.ImageInput.open(str(out))
        spec = inp.spec()
        assert spec.get_float_attribute("ExposureTime") == pytest.approx(1 / 125)
        assert spec.get_float_attribute("FNumber") == pytest.approx(2.8)
        assert tuple(spec.getattribute("Exif:ISOSpeedRatings")) == (800,)
        assert spec.get_string_attribute("Make") == "Cam"
        inp.close()
        order, got = exif_entries(out)
        assert [(t, y, c) for t, y, c, _ in got] == [(33434, 5, 1), (33437, 5, 1), (34855, 3, 1), (37510, 7, 12)]
        assert got[-1][3] == b"ASCII\0\0\0note"
        np.testing.assert_array_equal(cv2.imread(str(out))[..., ::-1], cc.correct(img, calibration(), device="cpu"))


def test_library_lines_never_block_when_stderr_goes_away():
    # `compcal ... 2>&1 | head`: the reader of stderr goes away; the relay must go on reading, or
    # C libraries writing to descriptor 2 would block once the pipe's 64 KB are full
    code = """if 1:
        import os
        from compcal_gpu._stderr import LibraryLines
        with LibraryLines():
            for i in range(4000):
                os.write(2, b"a C library's line number %d of its output\\\\n" % i)
        print("done", flush=True)
    """
    p = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    p.stderr.read(100)
    p.stderr.close()
    try:
        assert p.stdout.read() == b"done\n" and p.wait(timeout=60) == 0
    finally:
        p.kill()


def test_long_file_names_are_written(tmp_path, rng):
    # a 249-character name (the file system takes 255) failed: its temporary name ".NAME.XXXXXXXX.part.png"
    # was too long; the temporary name's NAME is cut short, and the stale-file check still knows it
    from compcal_gpu._io import is_partial_of, partial_path

    src = tmp_path / "in"
    src.mkdir()
    name = "é" * 60 + "a" * 125 + ".png"  # 249 bytes in UTF-8
    assert len(name.encode()) == 249
    img = smooth(rng, H, W, 3, np.uint8)
    write_image(src / name, img)
    calibration().save(tmp_path / "c.json")
    assert run_cli("correct", src, "-c", tmp_path / "c.json", "-o", tmp_path / "out", "--device", "cpu", "--quiet") == 0
    np.testing.assert_array_equal(read_image(tmp_path / "out" / name).pixels, cc.correct(img, calibration(), device="cpu"))
    tmp = partial_path(tmp_path / "out" / name)
    entry = os.path.basename(tmp)
    assert len(entry.encode()) <= 255 and is_partial_of(entry, name) and not is_partial_of(entry, "other.png")
    os.unlink(tmp)


@pytest.mark.parametrize("codecs", ["cpu", "gpu"])
def test_names_that_are_not_utf8_are_read_and_written(tmp_path, rng, codecs):
    # a Latin-1 name (an old file system, a camera card): Python holds its bytes as surrogates,
    # which OpenImageIO's bindings refused with a many-line "incompatible function arguments"
    from compcal_gpu.gpu_jpeg import available

    if codecs == "gpu" and not available():
        pytest.skip("nvImageCodec is not installed (pip install .[nvimgcodec])")
    src = tmp_path / "in"
    src.mkdir()
    imgs = {}
    for ext, c, dt in ((".png", 3, np.uint8), (".jpg", 3, np.uint8), (".tif", 1, np.uint16), (".exr", 3, np.float16)):
        name = os.fsdecode(b"caf\xe9" + ext.encode())
        imgs[name] = smooth(rng, H, W, c, dt)
        write_image(tmp_path / ("x" + ext), imgs[name])
        os.rename(tmp_path / ("x" + ext), src / name)
    calibration().save(tmp_path / "c.json")
    assert run_cli("correct", src, "-c", tmp_path / "c.json", "-o", tmp_path / "out", "--device", "cpu", "--codecs",
                   codecs, "--quiet") == 0
    assert sorted(os.listdir(tmp_path / "out")) == sorted(imgs)
    for name, img in imgs.items():
        got = read_image(tmp_path / "out" / name).pixels
        if name.endswith(".jpg"):  # (against the written pixels: JPEG's loss twice)
            assert np.abs(got.astype(int) - cc.correct(img, calibration(), device="cpu")).mean() < 6
        else:  # the pixels written, corrected
            np.testing.assert_array_equal(got, cc.correct(img, calibration(), device="cpu"))
