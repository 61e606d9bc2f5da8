"""Access to the Warp kernels, installed as ``compcal_gpu.kernels`` from the top-level ``kernels/``.

An installed package maps ``compcal_gpu.kernels`` onto ``kernels/`` (pyproject.toml). A source
checkout used without installing (``PYTHONPATH=.``) has no such mapping; then the folder beside
the package is mounted under the same name, so both ways import the one set of kernels."""
from __future__ import annotations

import importlib
import importlib.util
import os
import sys

_NAME = "compcal_gpu.kernels"


def kernels_module(name: str):
    """Import ``compcal_gpu.kernels.<name>``."""
    if _NAME not in sys.modules and importlib.util.find_spec(_NAME) is None:
        folder = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "kernels")
        spec = importlib.util.spec_from_file_location(_NAME, os.path.join(folder, "__init__.py"),
                                                      submodule_search_locations=[folder])
        if spec is None:
            raise ImportError(f"cannot find the Warp kernels ({_NAME}, or {folder})")
        mod = importlib.util.module_from_spec(spec)
        sys.modules[_NAME] = mod
        spec.loader.exec_module(mod)
    return importlib.import_module(f"{_NAME}.{name}")
