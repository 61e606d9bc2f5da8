"""Choosing a Corrector's build by timing it (compcal_gpu.tune), on Warp's CPU device."""
import json
import sys

import numpy as np
import pytest

import compcal_gpu as cc
from compcal_gpu import tune
from compcal_gpu._kernels import kernels_module

from test_correct import random_calibration, smooth_image

warp = pytest.importorskip("warp")

# two builds this suite compiles anyway (CPU defaults: 16 px, 8 frames; and 1 frame a thread)
TWO = [{"strip": 16, "frames_per_thread": 8, "words": False, "wstore": False}, {"strip": 16, "frames_per_thread": 1, "words": False, "wstore": False}]


def rgb_job(rng, n=4, h=19, w=44):
    frames = np.stack([smooth_image(rng, h, w, 3, np.uint8) for _ in range(n)])
    return frames, random_calibration(rng, "projective+k2", w, h)


def test_tune_keeps_the_fastest_and_the_bytes(rng, tmp_path):
    frames, cal = rgb_job(rng)
    ref = cc.Corrector(cal, frames.shape, np.uint8, device="cpu")(frames)
    corr = cc.Corrector(cal, frames.shape, np.uint8, device="cpu")
    path = tmp_path / "tune.json"
    res = corr.tune(frames, reps=2, choices=TWO, cache=path)
    assert res.success and not res.from_cache and not res.failed
    assert all(t > 0 for t in res.seconds.values())
    # frames a thread as built: at most the batch's 4
    assert set(res.seconds) == {"16 px, 4 frames", "16 px, 1 frames"}
    assert res.default == TWO[0] | {"frames_per_thread": 4, "band": 1, "quad": False}
    best = min(({"strip": 16, "frames_per_thread": f, "words": False, "wstore": False, "band": 1, "quad": False}
                for f in (4, 1)),
               key=lambda c: res.seconds[tune.label(c)])
    assert res.choice == best
    assert (corr.strip, corr.frames_per_thread, corr.fast_words) == (best["strip"], best["frames_per_thread"], False)
    assert res.speedup == pytest.approx(res.seconds[tune.label(res.default)] / res.seconds[tune.label(best)])
    np.testing.assert_array_equal(corr(frames), ref)
    # the next Corrector of the same job reads the choice, times nothing
    entry = json.loads(path.read_text())["entries"][res.key]
    assert entry["choice"] == best
    again = cc.Corrector(cal, frames.shape, np.uint8, device="cpu", frames_per_thread=3)
    hit = again.tune(reps=2, choices=TWO, cache=path)
    assert hit.from_cache and hit.seconds == {} and hit.choice == best
    assert again.frames_per_thread == best["frames_per_thread"]
    np.testing.assert_array_equal(again(frames), ref)
    # another job (another batch size) is another key: timed again, both kept
    other = cc.Corrector(cal, (2,) + frames.shape[1:], np.uint8, device="cpu")
    assert not other.tune(reps=1, choices=TWO, cache=path).from_cache
    assert len(json.loads(path.read_text())["entries"]) == 2


def test_tune_cache_that_is_corrupt_or_foreign_is_replaced(rng, tmp_path):
    frames, cal = rgb_job(rng, n=2)
    for text in ("{not json", json.dumps({"version": 0, "entries": {}}), json.dumps([1, 2])):
        path = tmp_path / "tune.json"
        path.write_text(text)
        res = cc.Corrector(cal, frames.shape, np.uint8, device="cpu").tune(reps=1, choices=TWO[:1], cache=path)
        assert res.success and not res.from_cache
        data = json.loads(path.read_text())
        assert data["version"] == tune.CACHE_VERSION and res.key in data["entries"]
    # a cached choice that is no longer a candidate is not taken
    data["entries"][res.key]["choice"] = {"strip": 5, "frames_per_thread": 1, "words": False, "wstore": False}
    path.write_text(json.dumps(data))
    assert not cc.Corrector(cal, frames.shape, np.uint8, device="cpu").tune(reps=1, choices=TWO[:1],
                                                                           cache=path).from_cache


def test_tune_cache_that_cannot_be_written_is_named_and_the_choice_kept(rng, tmp_path):
    frames, cal = rgb_job(rng, n=2)
    (tmp_path / "file").write_text("x")  # a file where the cache's folder would be
    corr = cc.Corrector(cal, frames.shape, np.uint8, device="cpu")
    res = corr.tune(reps=1, choices=TWO, cache=tmp_path / "file" / "tune.json")
    assert res.success and "tune cache not written" in res.message
    assert corr.frames_per_thread == res.choice["frames_per_thread"]


def test_tune_without_cache_writes_nothing_and_the_default_path(rng, tmp_path, monkeypatch):
    frames, cal = rgb_job(rng, n=2)
    monkeypatch.setenv("COMPCAL_TUNE_CACHE", str(tmp_path / "env.json"))
    assert tune.cache_path() == str(tmp_path / "env.json")
    cc.Corrector(cal, frames.shape, np.uint8, device="cpu").tune(reps=1, choices=TWO[:1], cache=False)
    assert not (tmp_path / "env.json").exists()
    cc.Corrector(cal, frames.shape, np.uint8, device="cpu").tune(reps=1, choices=TWO[:1])
    assert (tmp_path / "env.json").exists()
    monkeypatch.delenv("COMPCAL_TUNE_CACHE")
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert tune.cache_path() == str(tmp_path / "xdg" / "compcal-gpu" / "tune.json")


def test_tune_records_a_failing_candidate_and_takes_the_others(rng, tmp_path):
    # the words build does not apply to the float kernel (uint16): that candidate fails, the
    # other is timed and taken, and the values are the untuned Corrector's
    h, w = 13, 21
    frames = np.stack([smooth_image(rng, h, w, 3, np.uint16) for _ in range(3)])
    cal = random_calibration(rng, "projective", w, h)
    corr = cc.Corrector(cal, frames.shape, np.uint16, device="cpu")
    ref = corr(frames)
    res = corr.tune(reps=1, cache=False, choices=[{"strip": 16, "frames_per_thread": 3, "words": True, "wstore": False},
                                                   {"strip": 16, "frames_per_thread": 2, "words": False, "wstore": False}])
    assert res.success and res.choice["frames_per_thread"] == 2 and corr.kernel_frames == 2
    assert list(res.failed) == ["16 px, 3 frames, words"] and "words applies to" in res.failed["16 px, 3 frames, words"]
    np.testing.assert_array_equal(corr(frames), ref)
    only_bad = corr.tune(reps=1, cache=False, choices=[{"strip": 16, "frames_per_thread": 3, "words": True, "wstore": False}])
    assert not only_bad.success and "no candidate" in only_bad.message
    assert corr.kernel_frames == 2  # the build it had


def test_candidates_cover_strip_frames_and_words():
    cal = cc.Calibration("projective", cc.MODELS["projective"].pack({"xc": 20.0, "yc": 10.0}), (40, 20))
    rgb = cc.Corrector(cal, (8, 20, 40, 3), np.uint8, device="cpu")
    cands = tune.candidates(rgb)
    # the CPU defaults first
    assert cands[0] == {"strip": 16, "frames_per_thread": 8, "words": False, "wstore": False, "band": 1, "quad": False}
    # the default is one of the 12 strip x frames builds, and one of the 5 bands
    assert len(cands) == 1 + 12 + 12 + 5 - 2
    assert {(c["strip"], c["frames_per_thread"]) for c in cands if not c["words"]} == {
        (s, f) for s in (8, 16, 32) for f in (1, 2, 4, 8)}
    # the bands: the default build at each, every other candidate at the default band
    assert sorted(c["band"] for c in cands if c["band"] != 1) == [2, 4, 8, 16]
    assert all(dict(c, band=1) == cands[0] for c in cands if c["band"] != 1)
    # the word loads, the word stores and both, at the default strip and each frame count
    assert sorted((c["words"], c["wstore"], c["frames_per_thread"]) for c in cands if c["words"] or c["wstore"]) == [
        (wl, ws, f) for wl, ws in ((False, True), (True, False), (True, True)) for f in (1, 2, 4, 8)]
    assert {c["strip"] for c in cands if c["words"] or c["wstore"]} == {16}
    assert len(cands) == len({tune.label(c) for c in cands})
    grey = cc.Corrector(cal, (3, 20, 40, 1), np.uint8, device="cpu")  # no words; frames up to the batch
    assert not any(c["words"] or c["wstore"] for c in tune.candidates(grey))
    assert {c["frames_per_thread"] for c in tune.candidates(grey)} == {1, 2, 3}  # the default 8 is 3 here
    # one channel: the quad build at strips of 4 and 8 and each frame count (16 for 16 frames)
    assert not any(c["quad"] for c in cands)
    assert sorted((c["strip"], c["frames_per_thread"]) for c in tune.candidates(grey) if c["quad"]) == [
        (s, f) for s in (4, 8) for f in (1, 2)]
    grey16 = cc.Corrector(cal, (16, 20, 40, 1), np.uint8, device="cpu")
    assert sorted((c["strip"], c["frames_per_thread"]) for c in tune.candidates(grey16) if c["quad"]) == [
        (s, f) for s in (4, 8) for f in (1, 2, 4, 8, 16)]
    per_frame = cc.Corrector([cal] * 3, (3, 20, 40, 3), np.uint8, device="cpu")
    assert {c["frames_per_thread"] for c in tune.candidates(per_frame)} == {1}
    floats = cc.Corrector(cal, (8, 20, 40, 3), np.float32, device="cpu")
    assert {c["strip"] for c in tune.candidates(floats)} == {16} and not any(c["words"] for c in tune.candidates(floats))
    assert {c["band"] for c in tune.candidates(floats)} == {1}  # the band is the strip kernel's


def test_tune_and_configure_refuse_bad_arguments(rng):
    frames, cal = rgb_job(rng, n=2)
    corr = cc.Corrector(cal, frames.shape, np.uint8, device="cpu")
    for reps in (0, 1.5, True):
        with pytest.raises(ValueError, match=f"reps must be an integer of at least 1, got {reps!r}"):
            corr.tune(reps=reps, cache=False)
    with pytest.raises(ValueError, match="choices must hold at least one candidate"):
        corr.tune(choices=[], cache=False)
    for bad in ({"strip": 4}, TWO[0] | {"rows": 2}):
        with pytest.raises(ValueError, match="a choice must be a dict of strip, frames_per_thread, words, wstore and "
                                             "optionally band and quad, got"):
            corr.tune(choices=[bad], cache=False)
    for name, value in (("frames_per_thread", 2.0), ("band", True), ("band", "8")):
        with pytest.raises(ValueError, match=f"a choice's {name} must be an integer, got"):
            corr.tune(choices=[TWO[0] | {name: value}], cache=False)
    with pytest.raises(ValueError, match=r"frames must be \(2, 19, 44, 3\) uint8, got \(2, 19, 45, 3\)"):
        corr.tune(np.zeros((2, 19, 45, 3), np.uint8), choices=TWO[:1], cache=False)
    with pytest.raises(ValueError, match="strip must be an integer of at least 1, got 0"):
        corr.configure(0, 1)
    with pytest.raises(ValueError, match="frames_per_thread must be an integer of at least 1, got 0"):
        corr.configure(4, 0)
    for band in (0, True, 2.0):
        with pytest.raises(ValueError, match=f"band must be an integer of at least 1, got {band!r}"):
            corr.configure(4, 1, band=band)
    for band in (3, 12):
        with pytest.raises(ValueError, match=f"band must be a power of two, got {band}"):
            corr.configure(4, 1, band=band)
    with pytest.raises(ValueError, match="band must be a power of two, got 6"):
        kernels_module("strip_u8").get_kernel_strip(3, "constant", 11, band=6)
    grey = cc.Corrector(cal, (2, 19, 44, 1), np.uint8, device="cpu")
    with pytest.raises(ValueError, match="words applies to the uint8 bilinear strip kernel on 3 channels only"):
        grey.configure(4, 1, words=True)


def test_yuv_tune_tunes_both_planes(rng, tmp_path):
    n, h, w = 2, 16, 24
    frames = rng.integers(0, 256, (n, h * 3 // 2, w), dtype=np.uint8)
    cal = random_calibration(rng, "projective", w, h)
    ref = cc.correct_yuv420(frames, cal, device="cpu")
    yc = cc.Yuv420Corrector(cal, n, h, w, device="cpu")
    luma, chroma = yc.tune(reps=1, cache=tmp_path / "t.json", choices=[
        {"strip": 16, "frames_per_thread": f, "words": False, "wstore": False} for f in (2, 1)])
    assert luma.success and chroma.success and luma.key != chroma.key
    assert (yc.luma.frames_per_thread, yc.chroma.frames_per_thread) == (luma.choice["frames_per_thread"],
                                                                        chroma.choice["frames_per_thread"])
    np.testing.assert_array_equal(yc(frames), ref)


def test_tune_times_the_bands_and_a_choice_without_band_takes_the_default(rng):
    # a choice with a band: configured so; without: the device's default band (1 on the CPU)
    frames, cal = rgb_job(rng, n=2)
    corr = cc.Corrector(cal, frames.shape, np.uint8, device="cpu")
    ref = corr(frames)
    res = corr.tune(reps=1, cache=False, choices=[TWO[1] | {"band": 4}, TWO[1] | {"band": 3}])
    assert res.success and res.choice == TWO[1] | {"band": 4, "quad": False} and corr.band == 4
    assert list(res.failed) == ["16 px, 1 frames, band 3"] and "power of two" in res.failed["16 px, 1 frames, band 3"]
    np.testing.assert_array_equal(corr(frames), ref)
    res = corr.tune(reps=1, cache=False, choices=[TWO[1]])
    assert res.choice == TWO[1] | {"band": 1, "quad": False} and corr.band == 1
    assert tune.label(TWO[1] | {"band": 8}) == "16 px, 1 frames, band 8" and tune.label(TWO[1]) == "16 px, 1 frames"


def test_median_seconds_times_calls_back_to_back_and_checks_its_counts():
    # CPU device: the wall clock around each sample of `calls` calls, divided by `calls`
    import time

    calls = []

    def fn():
        calls.append(1)
        time.sleep(0.002)

    t = tune.median_seconds(fn, warp.get_device("cpu"), reps=3, warm=1, calls=4)
    assert len(calls) == 1 + 3 * 4
    assert 0.002 <= t < 0.05  # a call's time, not a sample's
    for name, kwargs in (("reps", {"reps": 0}), ("warm", {"reps": 1, "warm": -1}), ("calls", {"reps": 1, "calls": 0}),
                         ("calls", {"reps": 1, "calls": 1.5})):
        with pytest.raises(ValueError, match=f"{name} must be an integer of at least"):
            tune.median_seconds(fn, warp.get_device("cpu"), **kwargs)


def test_tune_times_the_quad_build_where_it_applies(rng):
    # a one-channel job: a quad choice is configured so and keeps the values within one code
    # value; a quad choice it cannot take (a strip of 6) fails and is recorded; on RGB a quad
    # choice fails the same way
    frames = np.stack([smooth_image(rng, 19, 44, 1, np.uint8) for _ in range(4)])
    cal = random_calibration(rng, "projective+k2", 44, 19)
    corr = cc.Corrector(cal, frames.shape, np.uint8, device="cpu")
    ref = corr(frames).astype(int)
    quad = {"strip": 4, "frames_per_thread": 4, "words": False, "wstore": False, "quad": True}
    res = corr.tune(reps=1, cache=False, choices=[quad, quad | {"strip": 6}])
    assert res.success and res.choice == quad | {"band": 1} and corr.fast_quad and corr.strip == 4
    assert list(res.failed) == ["6 px, 4 frames, quad"] and "quad applies" in res.failed["6 px, 4 frames, quad"]
    assert tune.label(quad) == "4 px, 4 frames, quad"
    d = np.abs(corr(frames).astype(int) - ref)
    assert d.max() <= 1 and np.mean(d == 0) > 0.99
    rgb, rcal = rgb_job(rng, n=2)
    bad = cc.Corrector(rcal, rgb.shape, np.uint8, device="cpu").tune(reps=1, cache=False, choices=[quad])
    assert not bad.success and "quad applies" in bad.failed["4 px, 2 frames, quad"]  # frames: at most the batch


def test_a_choice_without_quad_takes_the_default_configure_would(monkeypatch):
    # a choice that names no quad gets the device's default where the quad build takes the
    # strip, by the channels' unit (4 // channels pixels), as configure's default does: with the
    # quad build a default (as on a GPU), RGBA at a strip of 2 takes it, grey at 2 and RGB not
    monkeypatch.setitem(sys.modules["compcal_gpu.correct"].QUAD_DEFAULT, "cpu", True)
    cal = cc.Calibration("projective", cc.MODELS["projective"].pack({"xc": 20.0, "yc": 10.0}), (40, 20))
    base = {"strip": 2, "frames_per_thread": 1, "words": False, "wstore": False}
    for ch, want in ((4, True), (2, True), (1, False), (3, False)):
        corr = cc.Corrector(cal, (2, 20, 40, ch), np.uint8, device="cpu")
        (got,) = tune._effective(corr, [base])
        assert got["quad"] is want and corr.quad_takes(2) is want, (ch, got)
        corr.configure(2, 1)
        assert corr.fast_quad is want  # what configure builds for the same choice
