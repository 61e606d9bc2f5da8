"""compcal demo: the README's main job runs end to end and the correction recovers the scene."""
import os

import pytest

from compcal_gpu.demo import run_demo

pytest.importorskip("av", reason="PyAV is needed for the demo's clip")


def test_demo_runs_and_recovers_the_scene(tmp_path):
    lines = []
    r = run_demo(tmp_path, device="cpu", frames=6, log=lines.append)
    for name in ("grid.png", "calib.json", "before_after.png", "scene_corrected.png", "clip_distorted.mp4",
                 "clip_corrected.mp4", "clip_before_after.png", "report/detected.png", "report/summary.txt"):
        assert os.path.getsize(tmp_path / name) > 0, name
    # against the undistorted scene: the correction must recover it (bilinear resampling twice
    # and sub-pixel calibration error are what is left)
    assert r["psnr_after"] > 32 and r["psnr_after"] > r["psnr_before"] + 15
    assert r["fit_rms"] < 0.1 and r["table3"]["corrected_mean"] < 0.1 < r["table3"]["distorted_mean"]
    assert r["clip_frames"] == 6 and len(lines) == 5


def test_demo_rejects_a_negative_frame_count(tmp_path):
    with pytest.raises(ValueError, match="frames must be 0 \\(no clip\\) or more, got -3"):
        run_demo(tmp_path / "d", device="cpu", frames=-3)
    assert not (tmp_path / "d").exists()
