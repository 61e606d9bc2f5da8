import pathlib

import numpy as np
import pytest

SHARED_DATA = pathlib.Path(__file__).resolve().parents[1].parent / "shared" / "data"


@pytest.fixture
def rng():
    return np.random.default_rng(12345)


@pytest.fixture
def shared_data():
    if not SHARED_DATA.is_dir():
        pytest.skip(f"real data folder {SHARED_DATA} not present (it sits beside the checkout as ../shared/data)")
    return SHARED_DATA


def random_params(rng, model):
    """Random parameters of realistic size for ``model``, in its slot order."""
    full = {
        "k": rng.uniform(-2e-6, 2e-6), "xc": rng.uniform(250, 350), "yc": rng.uniform(250, 350),
        "a1": rng.uniform(-0.1, 0.1), "a2": rng.uniform(-0.1, 0.1), "a3": rng.uniform(-30, 30),
        "b1": rng.uniform(-0.1, 0.1), "b2": rng.uniform(-0.1, 0.1), "b3": rng.uniform(-30, 30),
        "c1": rng.uniform(-2e-4, 2e-4), "c2": rng.uniform(-2e-4, 2e-4), "k2": rng.uniform(-4e-12, 4e-12),
        "k3": rng.uniform(-4e-18, 4e-18),
    }
    if model.has_tangential:  # drawn only here, so the other models' draws stay as they were
        full.update(p1=rng.uniform(-1e-5, 1e-5), p2=rng.uniform(-1e-5, 1e-5))
    return model.pack({s: full[s] for s in model.slots})


@pytest.fixture
def small_disk(tmp_path):
    """A function ``size -> folder``: a tmpfs of ``size`` ("300k") mounted for the test, to fill up
    for real; skips where it cannot be mounted (root with CAP_SYS_ADMIN needed)."""
    import subprocess

    mounted = []

    def mount(size):
        path = tmp_path / f"disk{len(mounted)}"
        path.mkdir()
        p = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(path)], capture_output=True,
                           text=True)
        if p.returncode:
            pytest.skip(f"cannot mount a small tmpfs to fill ({p.stderr.strip() or 'mount failed'})")
        mounted.append(path)
        return path

    yield mount
    for path in mounted:
        subprocess.run(["umount", "-l", str(path)], capture_output=True)
