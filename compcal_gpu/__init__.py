"""compcal-gpu: calibrate compound (perspective + radial) image distortion from one photo of a grid
target, and correct images and videos with it on the GPU (Han & Kim 2001, fixed and extended)."""
from .calibration import Calibration, CalibrationError
from . import geometry
from .detect import Detection, DetectionError, detect
from .correct import Corrector, Yuv420Corrector, correct, correct_yuv420
from .fitting import FitResult, StageResult, fit
from .maps import remap_maps, stmap, write_stmap
from .models import MODELS, SLOT_ORDER, Model, get_model
from .synthetic import PAPER_START, PAPER_TRUE, grid_points, paper_case, random_case

__version__ = "0.1.0"

__all__ = [
    "Calibration", "CalibrationError", "Corrector", "Detection", "DetectionError", "FitResult", "Yuv420Corrector", "MODELS", "Model", "PAPER_START", "PAPER_TRUE", "SLOT_ORDER", "StageResult",
    "correct", "correct_yuv420", "detect", "fit", "geometry", "get_model", "grid_points", "paper_case", "random_case", "remap_maps", "stmap",
    "write_stmap",
]
