import argparse
import json
import subprocess
import sys
import tempfile

import cv2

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

    want = {"--interp": INTERPS, "--border": BORDERS, "--what": WHATS, "--target": TARGETS,
            "--mode": MODES, "--codecs": CODECS, "--jpeg-encoder": JPEG_ENCODERS, "--decoder": DECODERS}
    seen = set()
    parser = build_parser()
    subs = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)][0]
    for name, sub in subs.choices.items():
        for action in sub._actions:
            for flag in set(action.option_strings) & set(want):
                expect = CALIBRATE_TARGETS if (name, flag) == ("calibrate", "--target") else want[flag]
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
