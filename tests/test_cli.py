import argparse
import json
import subprocess
import sys
import tempfile

import cv2
import pytest

from compcal_gpu.cli import main


def run(*args):
    # run outside the checkout so that the installed package, not the source folder, is imported
    return subprocess.run([sys.executable, "-m", "compcal_gpu.cli", *args], capture_output=True, text=True,
                          cwd=tempfile.gettempdir())


def test_compcal_paper_prints_tables_and_writes_figures(tmp_path):
    p = run("paper", "--out", str(tmp_path))
    assert p.returncode == 0, p.stderr
    out = p.stdout
    assert "Table 1" in out and "Table 2" in out and "Fig. 9" in out
    assert "22.675877967678" in out  # the translation stage, ours and the paper's
    names = sorted(f.name for f in tmp_path.iterdir())
    assert names == ["fig05_ideal.png", "fig06_perspective.png", "fig07_radial.png", "fig08_compound.png",
                     "fig09_traditional_estimate.png", "fig10_proposed_estimate.png"]
    for n in names:
        img = cv2.imread(str(tmp_path / n))
        assert img is not None and img.shape == (600, 600, 3) and img.min() < 100


def test_usage_errors_exit_2_with_one_line():
    p = run("frobnicate")
    assert p.returncode == 2
    assert p.stderr.strip().count("\n") == 0 and "error" in p.stderr
    assert "Traceback" not in p.stderr


def test_no_command_exits_2():
    assert run().returncode == 2


def test_unwritable_output_is_a_one_line_error(tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("x")
    p = run("paper", "--out", str(blocker / "sub"))
    assert p.returncode == 2
    assert "Traceback" not in p.stderr and p.stderr.startswith("compcal: error:")
    # an output folder that is a file: refused up front, in one line naming it, the file kept
    for args in (["paper", "--out", str(blocker)], ["demo", "--out", str(blocker)]):
        p = run(*args)
        assert p.returncode == 2 and "file: exists and is not a folder" in p.stderr, p.stderr
        assert p.stderr.count("\n") == 1 and blocker.read_text() == "x"


def test_cli_choices_match_the_library():
    """The command line lists its choices literally (so that it starts without importing the
    library); each list must equal the constant the library validates against."""
    from compcal_gpu.batch import CODECS, JPEG_ENCODERS
    from compcal_gpu.calibrate import CALIBRATE_TARGETS
    from compcal_gpu.cli import build_parser
    from compcal_gpu.correct import BORDERS, INTERPS, WHATS
    from compcal_gpu.detect import TARGETS
    from compcal_gpu.geometry import MODES
    from compcal_gpu.video import DECODERS
    from compcal_gpu.views import PLANES

    want = {"--interp": INTERPS, "--border": BORDERS, "--what": WHATS, "--target": TARGETS,
            "--mode": MODES, "--codecs": CODECS, "--jpeg-encoder": JPEG_ENCODERS, "--decoder": DECODERS,
            "--planes": PLANES}
    seen = set()
    parser = build_parser()
    subs = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)][0]
    for name, sub in subs.choices.items():
        for action in sub._actions:
            for flag in set(action.option_strings) & set(want):
                expect = CALIBRATE_TARGETS if (name in ("calibrate", "check") and flag == "--target") else want[flag]
                assert tuple(action.choices) == tuple(expect), (name, flag)
                seen.add(flag)
    assert seen == set(want)


def test_calibrate_and_synth_keep_existing_files_unless_overwrite(tmp_path, capsys):
    """Like correct and video: an existing output is refused before the work (exit 2, the file
    untouched) and replaced with --overwrite."""
    img, truth, cal = tmp_path / "g.png", tmp_path / "g.truth.json", tmp_path / "c.json"
    assert main(["synth", str(img), "--size", "320x240", "--spacing", "20"]) == 0
    for path, other in ((img, truth), (truth, img)):
        before = path.read_bytes()
        path.write_bytes(b"precious")
        other.unlink()  # (either one existing is refused)
        assert main(["synth", str(img), "--size", "320x240", "--spacing", "20"]) == 2
        assert f"{path}: exists already; pass --overwrite" in capsys.readouterr().err
        assert path.read_bytes() == b"precious"
        assert main(["synth", str(img), "--size", "320x240", "--spacing", "20", "--overwrite"]) == 0
        assert path.read_bytes() == before
    cal.write_bytes(b"precious")
    assert main(["calibrate", str(img), "-o", str(cal)]) == 2
    assert f"{cal}: exists already; pass --overwrite" in capsys.readouterr().err and cal.read_bytes() == b"precious"
    assert main(["calibrate", str(img), "-o", str(cal), "--overwrite"]) == 0
    assert json.loads(cal.read_text())["format"] == "compcal/1"


def _saved_calibration(tmp_path, w=48, h=36):
    import numpy as np

    from test_correct import random_calibration

    cal = random_calibration(np.random.default_rng(7), "projective+k2", w, h)
    path = tmp_path / "c.json"
    cal.save(path)
    return cal, path


def test_maps_writes_each_format_by_its_extension(tmp_path, capsys):
    import numpy as np
    import OpenImageIO as oiio

    import compcal_gpu as cc

    cal, c = _saved_calibration(tmp_path)
    assert main(["maps", "-c", str(c), "-o", str(tmp_path / "st.exr"), "--direction", "backward"]) == 0
    assert "backward STMap for 48x36 inputs" in capsys.readouterr().err
    inp = oiio.ImageInput.open(str(tmp_path / "st.exr"))
    np.testing.assert_array_equal(inp.read_image("float"), cc.stmap(cal, (48, 36), "backward"))
    inp.close()
    # --size: the images to correct (here larger than the calibration's), with --mode and --what
    assert main(["maps", "-c", str(c), "-o", str(tmp_path / "m.npz"), "--size", "64x40", "--mode", "full",
                 "--what", "lens"]) == 0
    with np.load(tmp_path / "m.npz") as z:
        mx, my = cc.remap_maps(cal, (64, 40), mode="full", what="lens")
        np.testing.assert_array_equal(z["map_x"], mx)
        np.testing.assert_array_equal(z["map_y"], my)
    assert main(["maps", "-c", str(c), "-o", str(tmp_path / "ff.pgm")]) == 0
    err = capsys.readouterr().err
    assert f"-i {tmp_path / 'ff_x.pgm'} -i {tmp_path / 'ff_y.pgm'} -lavfi" in err
    for name, want in zip(("ff_x.pgm", "ff_y.pgm"), cc.ffmpeg_maps(cal, (48, 36))):
        np.testing.assert_array_equal(cv2.imread(str(tmp_path / name), cv2.IMREAD_UNCHANGED), want)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["c.json", "ff_x.pgm", "ff_y.pgm", "m.npz", "st.exr"]


def test_maps_refusals_are_one_line_and_write_nothing(tmp_path, capsys):
    _, c = _saved_calibration(tmp_path)
    cases = [(["-o", str(tmp_path / "m.png")], "m.png: the map format is picked by the extension: .exr (STMap), "
              ".npz (OpenCV maps), .pgm (FFmpeg remap maps)"),
             (["-o", str(tmp_path / "m.npz"), "--direction", "backward"],
              "m.npz: --direction backward is written only as an STMap (.exr)")]
    for args, msg in cases:
        assert main(["maps", "-c", str(c), *args]) == 2
        err = capsys.readouterr().err
        assert msg in err and err.count("\n") == 1, err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["c.json"]
    # an existing output (here one of FFmpeg's two) is kept unless --overwrite, and nothing is written
    (tmp_path / "f_y.pgm").write_bytes(b"precious")
    assert main(["maps", "-c", str(c), "-o", str(tmp_path / "f.pgm")]) == 2
    assert f"{tmp_path / 'f_y.pgm'}: exists already; pass --overwrite" in capsys.readouterr().err
    assert (tmp_path / "f_y.pgm").read_bytes() == b"precious" and not (tmp_path / "f_x.pgm").exists()
    assert main(["maps", "-c", str(c), "-o", str(tmp_path / "f.pgm"), "--overwrite"]) == 0
    assert cv2.imread(str(tmp_path / "f_y.pgm"), cv2.IMREAD_UNCHANGED).shape == (36, 48)
    capsys.readouterr()
    # a calibration file with NaN: its one line, no output
    bad = tmp_path / "bad.json"
    d = json.loads(c.read_text())
    d["coefficients"]["k"] = float("nan")
    bad.write_text(json.dumps(d))  # (json writes NaN)
    assert main(["maps", "-c", str(bad), "-o", str(tmp_path / "n.exr")]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"compcal: error: {bad}") and err.count("\n") == 1, err
    assert not (tmp_path / "n.exr").exists()


def test_calibrate_warns_where_the_fit_extrapolates_and_info_describes_the_file(tmp_path, capsys):
    import numpy as np

    import compcal_gpu as cc
    from compcal_gpu.uncertainty import uncertainty_map

    # a small chessboard (6x6 squares of 40 px) in the middle of a 960x720 photo of a wide lens
    img, c = tmp_path / "b.png", tmp_path / "c.json"
    assert main(["synth", str(img), "--target", "chessboard", "--cells", "3", "--size", "960x720", "--spacing", "40",
                 "--noise", "2"]) == 0
    capsys.readouterr()
    assert main(["calibrate", str(img), "--target", "chessboard", "-o", str(c), "--model", "projective+k2"]) == 0
    out, err = capsys.readouterr()
    cal = cc.Calibration.load(c)
    um = uncertainty_map(cal)
    assert um.max > 1.0
    x, y = um.max_at
    assert (f"b.png: the correction is uncertain by up to {um.max:.2g} px (1 sigma) at ({x:.0f}, {y:.0f}), where the "
            f"fit extrapolates beyond the grid") in err
    assert f"median {um.median:.3g} px, max {um.max:.3g} px" in out
    assert main(["info", str(c)]) == 0
    out = capsys.readouterr().out
    assert out.startswith(f"{c}: model projective+k2, from b.png (sha256 ")
    assert f"fitted to {cal.fit['n_points']} points" in out and "ideal frame 960x720" in out
    for name, v in cal.coefficients.items():
        assert f"{name:>3} = {v: .10g}  +- {cal.fit['stderr'][name]:.3g}" in out
    assert f"max {um.max:.3g} px at ({x:.0f}, {y:.0f})" in out
    assert "--what all on 960x720 images:" in out and "--mode crop:" in out
    # --size: the images it will correct
    assert main(["info", str(c), "--size", "480x360"]) == 0
    assert "--what lens on 480x360 images:" in capsys.readouterr().out
    # --json: the same facts for scripts
    assert main(["info", str(c), "--json"]) == 0
    j = json.loads(capsys.readouterr().out)
    assert j["file"] == str(c) and j["model"] == "projective+k2" and j["fit"]["n_points"] == cal.fit["n_points"]
    assert j["coefficients"] == pytest.approx(cal.coefficients, rel=1e-12) and j["stderr"] == cal.fit["stderr"]
    assert j["uncertainty"]["max"] == pytest.approx(um.max) and j["uncertainty"]["max_at"] == [x, y]
    assert j["what"]["all"]["empty_fraction"] == pytest.approx(cal.empty_fraction())
    assert j["what"]["lens"]["crop"]["size"] == [960, 720] and j["input_size"] == [960, 720]
    # a calibration without its fit's covariance (written by hand): the rest, and "unknown"
    d = json.loads(c.read_text())
    del d["fit"]
    (tmp_path / "hand.json").write_text(json.dumps(d))
    assert main(["info", str(tmp_path / "hand.json")]) == 0
    out = capsys.readouterr().out
    assert "correction uncertainty: unknown, no fit covariance in the calibration" in out and "+-" not in out
    assert main(["info", str(tmp_path / "hand.json"), "--json"]) == 0
    j = json.loads(capsys.readouterr().out)
    assert j["uncertainty"] is None and j["stderr"] is None and j["fit"] == {}
    assert np.isfinite(um.centre)


def test_calibrate_from_several_photos_of_a_small_grid(tmp_path, capsys):
    import compcal_gpu as cc

    paths = []
    for k, at in enumerate(["479.5,359.5", "200,150", "760,150", "200,570", "760,570"]):
        paths.append(str(tmp_path / f"p{k}.png"))
        assert main(["synth", paths[-1], "--target", "chessboard", "--cells", "3", "--size", "960x720", "--spacing",
                     "40", "--at", at, "--noise", "2", "--model", "projective+k2"]) == 0
    capsys.readouterr()
    c = tmp_path / "c.json"
    assert main(["calibrate", *paths, "--target", "chessboard", "--model", "projective+k2", "-o", str(c), "--report",
                 str(tmp_path / "rep")]) == 0
    out, err = capsys.readouterr()
    cal = cc.Calibration.load(c)
    per = ", ".join(f"{v['n_points']} ({v['rms']:.3f} px)" for v in cal.fit["views"])
    assert f"{', '.join(paths)}: {cal.fit['n_points']} points in 5 photos: {per}, model projective+k2" in out
    assert "compcal: warning" not in err and (tmp_path / "rep" / "coverage.png").exists()
    assert all(v["n_points"] >= 15 for v in cal.fit["views"])
    assert len(cal.fit["views"]) == 5 and cc.uncertainty_map(cal).max < 0.5
    # the first photo alone: warned (and that --planes needs several)
    assert main(["calibrate", paths[0], "--target", "chessboard", "--model", "projective+k2", "-o",
                 str(tmp_path / "one.json"), "--planes", "each"]) == 0
    err = capsys.readouterr().err
    assert "the correction is uncertain by up to" in err
    assert f"--planes each is for several photos; {paths[0]} is fitted alone" in err
    # refusals: one line, exit 2, no calibration written
    for args, msg in ((["--model", "paper"], "model must be one of ('projective', 'projective+k2', "
                        "'projective+k2+k3', 'projective+k2+p', 'projective+k2+k3+p', 'auto') for several "
                        "photos, got 'paper'"),):
        assert main(["calibrate", *paths[:2], "--target", "chessboard", "-o", str(tmp_path / "x.json"), *args]) == 2
        e = capsys.readouterr().err
        assert msg in e and e.count("\n") == 1, e
    assert not (tmp_path / "x.json").exists()
    assert main(["synth", str(tmp_path / "bad.png"), "--at", "1,2,3"]) == 2
    assert "--at must be X,Y (two numbers, ideal px), got '1,2,3'" in capsys.readouterr().err


def test_measure_on_the_plane_of_a_rendered_grid(tmp_path, capsys):
    # a rendered line grid calibrated with --pitch 5mm: the distance between any two of the truth's
    # crossings, measured from their photo positions, is 5 mm times their lattice distance
    import numpy as np

    import compcal_gpu as cc

    img, cal = tmp_path / "g.png", tmp_path / "c.json"
    assert main(["synth", str(img), "--size", "640x480", "--spacing", "40"]) == 0
    assert main(["calibrate", str(img), "--pitch", "5mm", "-o", str(cal)]) == 0
    pts = [p for p in json.loads((tmp_path / "g.truth.json").read_text())["points"] if p["visible"]]
    rng = np.random.default_rng(3)
    pick = rng.choice(len(pts), 40, replace=False)
    args = [f"{pts[k]['x']},{pts[k]['y']}" for k in pick]
    capsys.readouterr()
    assert main(["measure", "-c", str(cal), "--json", *args]) == 0
    got = json.loads(capsys.readouterr().out)
    assert got["unit"] == "mm"
    want = [5.0 * np.hypot(pts[a]["i"] - pts[b]["i"], pts[a]["j"] - pts[b]["j"]) for a, b in zip(pick[:-1], pick[1:])]
    np.testing.assert_allclose(got["distances"], want, atol=0.01)
    assert main(["info", str(cal)]) == 0
    assert "grid pitch 5 mm" in capsys.readouterr().out
    # the plane's positions back to the photo
    c = cc.Calibration.load(cal)
    plane = np.array([p["plane"] for p in got["points"]])
    np.testing.assert_allclose(c.from_plane(plane), [p["photo"] for p in got["points"]], atol=1e-6)
    # crossings found in the corrected image (cc.correct's default geometry) measured with --corrected
    fixed = cc.correct(cv2.imread(str(img), cv2.IMREAD_GRAYSCALE), c, device="cpu")
    det = cc.detect(fixed if fixed.ndim == 2 else fixed[..., 0], "lines")
    sel = rng.choice(len(det.points), 30, replace=False)
    assert main(["measure", "-c", str(cal), "--corrected", "--json", *(f"{x},{y}" for x, y in det.points[sel])]) == 0
    steps = json.loads(capsys.readouterr().out)["distances"]
    lattice = [5.0 * np.hypot(*(det.indices[a] - det.indices[b])) for a, b in zip(sel[:-1], sel[1:])]
    np.testing.assert_allclose(steps, lattice, atol=0.02)
    # points from a file, the plain output
    f = tmp_path / "p.csv"
    f.write_text("\n".join(a.replace(",", ", ") for a in args[:3]) + "\n")
    assert main(["measure", "-c", str(cal), "--file", str(f)]) == 0
    out = capsys.readouterr().out
    assert out.count(" mm") >= 3 and "path length" in out


def test_measure_refusals(tmp_path, capsys):
    img, cal, bare = tmp_path / "g.png", tmp_path / "c.json", tmp_path / "b.json"
    assert main(["synth", str(img), "--size", "320x240", "--spacing", "20"]) == 0
    assert main(["calibrate", str(img), "-o", str(bare)]) == 0
    capsys.readouterr()
    assert main(["measure", "-c", str(bare), "10,10"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and str(bare) in err and "--pitch" in err
    for bad in ("5furlong", "0mm", "mm", "nan"):
        with pytest.raises(SystemExit) as exc:
            main(["calibrate", str(img), "--pitch", bad, "-o", str(cal)])
        assert exc.value.code == 2 and "pitch must be a positive length" in capsys.readouterr().err
    assert not cal.exists()
    assert main(["calibrate", str(img), "--pitch", "0.2in", "-o", str(cal)]) == 0
    capsys.readouterr()
    with pytest.raises(SystemExit):
        main(["measure", "-c", str(cal), "10;10"])
    assert "a point must be X,Y" in capsys.readouterr().err
    assert main(["measure", "-c", str(cal)]) == 2
    assert "no points" in capsys.readouterr().err
    f = tmp_path / "p.txt"
    f.write_text("1 2 3\n")
    assert main(["measure", "-c", str(cal), "--file", str(f)]) == 2
    assert f"{f}: needs two finite columns" in capsys.readouterr().err
    # a NaN pitch in the file: refused on loading, naming the file
    d = json.loads(cal.read_text())
    assert d["ideal"]["pitch"] == 0.2 and d["ideal"]["unit"] == "in"
    d["ideal"]["pitch"] = -1
    cal.write_text(json.dumps(d))
    assert main(["measure", "-c", str(cal), "10,10"]) == 2
    err = capsys.readouterr().err
    assert str(cal) in err and "ideal.pitch must be positive" in err
