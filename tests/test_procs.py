"""compcal correct over worker processes (compcal_gpu.procs): the same outputs and reports as one
process, a killed worker fails exactly its unfinished files, a killed job stops its workers."""
import json
import os
import shutil
import signal
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

import compcal_gpu as cc
from compcal_gpu.batch import BatchOptions, Job, correct_files, job_processes, plan_jobs
from compcal_gpu.images import read_image, write_image
from compcal_gpu.procs import PROCS_GPU_JPEG, PROCS_MIN_FILES, Workers
from compcal_gpu.progress import Progress
from interruptible import compcal_command
from test_batch import calibration, digest, make_tree, run_cli, smooth


def test_processes_give_the_outputs_and_reports_of_one_process(tmp_path, rng):
    src, cal_path, files = make_tree(tmp_path, rng)
    (src / "corrupt.jpg").write_bytes(b"\xff\xd8\xff\xe0 this is not a jpeg")
    write_image(src / "sub" / "wrong_size.png", np.zeros((50, 64, 3), np.uint8))
    before = digest(src)
    reports = {}
    for procs in (1, 3):
        out = tmp_path / f"out{procs}"
        assert run_cli("correct", src, "-c", cal_path, "-o", out, "--device", "cpu", "--quiet", "--procs", procs,
                       "--summary", tmp_path / f"s{procs}.json") == 1
        reports[procs] = json.loads((tmp_path / f"s{procs}.json").read_text())
    assert digest(src) == before  # inputs untouched
    one, three = digest(tmp_path / "out1"), digest(tmp_path / "out3")
    assert sorted(one) == sorted(three) == sorted(files)
    assert {k: v[0] for k, v in one.items()} == {k: v[0] for k, v in three.items()}  # byte for byte
    assert reports[3]["failed"] == reports[1]["failed"] and len(reports[3]["failed"]) == 2
    assert (reports[3]["done"], reports[3]["total"]) == (reports[1]["done"], reports[1]["total"]) == (len(files), 7)
    # (the processes that took part: a worker not yet started when this process had done every
    # file is not waited for, so 1 to 3 on a job this small)
    assert reports[3]["device"] in {f"cpu ({n} processes)" for n in (1, 2, 3)} and reports[1]["device"] == "cpu"


def test_progress_counts_every_workers_files(tmp_path, rng):
    src = tmp_path / "in"
    src.mkdir()
    for i in range(9):
        write_image(src / f"f{i}.png", smooth(rng, 48, 64, 3, np.uint8))
    (src / "bad.png").write_bytes(b"garbage")
    calibration().save(tmp_path / "c.json")
    jobs, _ = plan_jobs([src], tmp_path / "out", tmp_path / "c.json")
    progress = Progress(len(jobs), quiet=True)
    s = correct_files(calibration(), jobs, BatchOptions(device="cpu", procs=2), progress)
    assert (progress.done, progress.failed) == (10, 1)
    assert (s.done, len(s.failed)) == (9, 1) and "bad.png: not a readable image" in s.failed[0]["error"]


def test_a_killed_worker_fails_its_unfinished_files_and_the_others_go_on(tmp_path, rng):
    src, out = tmp_path / "in", tmp_path / "out"
    src.mkdir()
    w, h, n = 320, 240, 40
    for i in range(n):
        write_image(src / f"f{i:03d}.png", smooth(rng, h, w, 3, np.uint8))
    cal = calibration(w, h)
    cal.save(tmp_path / "c.json")
    jobs, _ = plan_jobs([src], out, tmp_path / "c.json")
    opts = BatchOptions(device="cpu", batch=1, jobs=1)
    with Workers(cal, opts, 2) as workers:
        got = {}
        t = threading.Thread(target=lambda: got.update(s=workers.run(jobs, local=False)))
        t.start()
        deadline = time.time() + 120
        while time.time() < deadline and len(os.listdir(out) if out.exists() else []) < 4:
            time.sleep(0.02)
        os.kill(workers.pids[0], signal.SIGKILL)
        t.join(300)
        s = got["s"]
        finals = sorted(f for f in os.listdir(out) if not f.startswith("."))
        for f in finals:  # every file under a final name is complete and right
            np.testing.assert_array_equal(read_image(out / f).pixels,
                                          cc.correct(read_image(src / f).pixels, cal, device="cpu"))
        # the worker left takes all the next run's files (the gone one is asked for nothing)
        shutil.rmtree(out)
        again = workers.run(jobs[:6], local=False)
        assert (again.done, again.failed) == (6, []) and again.device == "cpu (1 processes)"
        # with no worker left and the parent not working, every file fails by name
        os.kill(workers.pids[1], signal.SIGKILL)
        time.sleep(0.5)
        none_left = workers.run(jobs[:3], local=False)
    failed = {os.path.basename(f["file"]): f["error"] for f in s.failed}
    assert s.done + len(failed) == n and failed
    unwritten = {f"f{i:03d}.png" for i in range(n)} - set(finals)
    # every file not written fails; so may one written but not yet reported when the worker died
    # (its output, checked above, is whole and right)
    assert unwritten <= set(failed) and len(set(failed) - unwritten) <= 2 and s.done <= len(finals)
    assert len(failed) <= 32 + 4  # what the killed worker had been given, not what was left
    for name, msg in failed.items():
        assert msg.startswith(str(src / name)) and "worker process 0 ended with exit code -9 before this file" in msg
    assert none_left.done == 0 and [f["file"] for f in none_left.failed] == [j.src for j in jobs[:3]]
    assert all(f["error"].endswith("not corrected: no worker process left") for f in none_left.failed)


def test_the_parent_works_while_its_workers_start(tmp_path, rng):
    # a job over processes starts on its files at once in its own pipeline: with the workers
    # still starting (or never asked), the parent alone corrects what it takes, and right
    src = tmp_path / "in"
    src.mkdir()
    for i in range(6):
        write_image(src / f"f{i}.png", smooth(rng, 48, 64, 3, np.uint8))
    cal = calibration()
    cal.save(tmp_path / "c.json")
    jobs, _ = plan_jobs([src], tmp_path / "out", tmp_path / "c.json")
    with Workers(cal, BatchOptions(device="cpu"), 1) as workers:
        os.kill(workers.pids[0], signal.SIGKILL)  # a worker that never starts
        s = workers.run(jobs)
    assert (s.done, s.failed) == (6, []) and s.device == "cpu (1 processes)"
    for j in jobs:
        np.testing.assert_array_equal(read_image(j.dst).pixels, cc.correct(read_image(j.src).pixels, cal,
                                                                         device="cpu"))


def test_a_job_ends_with_its_files_and_its_idle_workers_take_the_next_run(tmp_path, rng):
    # workers that have not asked for files by the time this process has done them all (here:
    # stopped, as if still starting) are not waited for: the run ends with its files; once they
    # go on, they read the answer left for them, end that run and take the next one's files right
    src1, src2 = tmp_path / "in1", tmp_path / "in2"
    for d, n in ((src1, 3), (src2, 8)):
        d.mkdir()
        for i in range(n):
            write_image(d / f"f{i}.png", smooth(rng, 48, 64, 3, np.uint8))
    cal = calibration()
    cal.save(tmp_path / "c.json")
    jobs1, _ = plan_jobs([src1], tmp_path / "out1", tmp_path / "c.json")
    jobs2, _ = plan_jobs([src2], tmp_path / "out2", tmp_path / "c.json")
    with Workers(cal, BatchOptions(device="cpu"), 2) as workers:
        for pid in workers.pids:
            os.kill(pid, signal.SIGSTOP)
        got = {}
        t = threading.Thread(target=lambda: got.update(s=workers.run(jobs1)), daemon=True)
        t.start()
        t.join(120)
        assert not t.is_alive(), "the run waited for workers that never asked for files"
        for pid in workers.pids:
            os.kill(pid, signal.SIGCONT)
        s2 = workers.run(jobs2, local=False)  # the workers alone
    s1 = got["s"]
    assert (s1.done, s1.failed) == (3, []) and s1.device == "cpu (1 processes)"
    assert (s2.done, s2.failed) == (8, []) and s2.device == "cpu (2 processes)"
    for j in jobs1 + jobs2:
        np.testing.assert_array_equal(read_image(j.dst).pixels, cc.correct(read_image(j.src).pixels, cal,
                                                                         device="cpu"))


@pytest.mark.parametrize("sig", [signal.SIGKILL, signal.SIGTERM])
def test_a_killed_job_stops_its_workers_and_leaves_no_partial_file(tmp_path, rng, sig):
    """The job's own process killed (kill -9 too): its workers stop rather than write on, no file
    under a final name is partial; SIGTERM leaves no temporary file and exits 143."""
    src, out = tmp_path / "in", tmp_path / "out"
    src.mkdir()
    w, h, n = 320, 240, 60
    for i in range(n):
        write_image(src / f"f{i:03d}.png", smooth(rng, h, w, 3, np.uint8))
    calibration(w, h).save(tmp_path / "c.json")
    cmd = compcal_command("correct", src, "-c", tmp_path / "c.json", "-o", out, "--device", "cpu", "--batch", "1",
                          "--jobs", "1", "--quiet", "--procs", "2")
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(sys.path))
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 120

    def finals():
        return sorted(f for f in os.listdir(out) if not f.startswith(".")) if out.exists() else []

    while time.time() < deadline and proc.poll() is None and len(finals()) < 4:
        time.sleep(0.02)
    proc.send_signal(sig)
    proc.wait()
    time.sleep(3)  # time for workers that went on to write more
    seen = finals()
    time.sleep(2)
    assert finals() == seen and 0 < len(seen) < n, f"the workers went on or the run was not cut (exit {proc.returncode})"
    if sig == signal.SIGTERM:
        assert proc.returncode == 143
        assert [f for f in os.listdir(out) if f.startswith(".")] == []
    cal = calibration(w, h)
    for f in seen:
        np.testing.assert_array_equal(read_image(out / f).pixels,
                                      cc.correct(read_image(src / f).pixels, cal, device="cpu"))
    # a rerun with --resume completes the rest
    assert run_cli("correct", src, "-c", tmp_path / "c.json", "-o", out, "--device", "cpu", "--resume", "--quiet",
                   "--procs", "2", "--summary", tmp_path / "s.json") == 0
    r = json.loads((tmp_path / "s.json").read_text())
    assert r["skipped"] >= len(seen) and r["done"] + r["skipped"] == n
    assert finals() == sorted(os.listdir(src))


def test_job_processes_rule_and_checks():
    jpegs = [Job(f"/in/{i}.jpg", f"/out/{i}.jpg") for i in range(PROCS_MIN_FILES)]
    auto = BatchOptions()
    assert job_processes(auto, len(jpegs), len(jpegs), gpu_jpeg=True, cuda=True) == PROCS_GPU_JPEG
    # too few to pay the workers' start
    assert job_processes(auto, len(jpegs) - 1, len(jpegs) - 1, gpu_jpeg=True, cuda=True) == 1
    assert job_processes(auto, len(jpegs), len(jpegs), gpu_jpeg=False, cuda=True) == 1
    assert job_processes(auto, len(jpegs), len(jpegs), gpu_jpeg=True, cuda=False) == 1
    pngs = [Job(f"/in/{i}.png", f"/out/{i}.png") for i in range(PROCS_MIN_FILES)]
    assert job_processes(auto, len(pngs), 0, gpu_jpeg=True, cuda=True) == 1
    assert job_processes(BatchOptions(procs=4), 2, 0, gpu_jpeg=False, cuda=False) == 2  # no more than the jobs
    assert job_processes(BatchOptions(procs=4), len(pngs), 0, gpu_jpeg=False, cuda=False) == 4
    for bad in (-1, 1.5, True, "2"):
        with pytest.raises(ValueError, match=f"procs must be 0 \\(auto\\) or a number of processes, got {bad!r}"):
            BatchOptions(procs=bad)
    for bad in (0, True, 2.0):
        with pytest.raises(ValueError, match=f"n must be an integer of at least 1, got {bad!r}"):
            Workers(calibration(), BatchOptions(), bad)


def test_jpeg_on_gpu_rule(rng):
    # auto: the GPU JPEG path on CUDA devices for enough files, or where this process has set the
    # GPU codecs up already (their set-up is what small folders would pay for); gpu / cpu as asked
    from compcal_gpu.batch import GPU_JPEG_MIN_FILES, jpeg_on_gpu
    from compcal_gpu.gpu_jpeg import available, codecs_set_up

    assert jpeg_on_gpu("gpu", 0, cuda=False) and not jpeg_on_gpu("cpu", 10 ** 6, cuda=True)
    assert not jpeg_on_gpu("auto", 10 ** 6, cuda=False)
    assert not codecs_set_up()  # no CUDA codec in this process (CI has no GPU)
    assert not jpeg_on_gpu("auto", GPU_JPEG_MIN_FILES - 1, cuda=True)
    assert jpeg_on_gpu("auto", GPU_JPEG_MIN_FILES, cuda=True) == available()


def test_cpu_codecs_do_not_count_as_gpu_codecs_set_up():
    from compcal_gpu.gpu_jpeg import available, codecs_set_up, give_codec, take_codec

    if not available():
        pytest.skip("nvImageCodec is not installed")
    import warp as wp

    give_codec(take_codec(wp.get_device("cpu")))  # a CPU codec in the pool: not the GPU set-up
    assert not codecs_set_up()
