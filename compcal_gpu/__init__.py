"""compcal-gpu: calibrate compound (perspective + radial) image distortion from one photo of a grid
target, and correct images and videos with it on the GPU (Han & Kim 2001, fixed and extended)."""
from .calibration import Calibration, CalibrationError
from . import geometry
from .detect import Detection, DetectionError, detect
from .calibrate import CalibrationRun, calibrate_detection, calibrate_image, calibrate_images, calibrate_views
from .video_views import calibrate_video
from .correct import Corrector, Yuv420Corrector, correct, correct_yuv420
from .tune import TuneResult
from .fitting import FitResult, StageResult, fit
from .batch import BatchOptions, BatchSummary, correct_files, plan_jobs
from .images import ImageError, read_image, write_image
from .maps import ffmpeg_maps, remap_maps, stmap, write_ffmpeg_maps, write_opencv_maps, write_stmap
from .uncertainty import UncertaintyMap, position_covariance, position_sigma, uncertainty_map
from .compare import CalibrationDiff, compare_calibrations
from .multi import DevicePool, correct_batches, resolve_devices
from .video import VideoError, VideoOptions, VideoSummary, correct_video
from .models import MODELS, SLOT_ORDER, Model, get_model
from .opencv_model import from_opencv, read_opencv_file, to_opencv, write_opencv_file
from .synthetic import PAPER_START, PAPER_TRUE, grid_points, paper_case, random_case

__version__ = "0.1.0"

__all__ = [
    "BatchOptions", "BatchSummary", "DevicePool", "ImageError", "VideoError", "VideoOptions", "VideoSummary",
    "correct_batches", "correct_files", "correct_video", "plan_jobs", "read_image", "resolve_devices",
    "write_image", "Calibration", "CalibrationError", "CalibrationRun", "calibrate_detection",
    "calibrate_image", "calibrate_images", "calibrate_video", "calibrate_views", "Corrector", "TuneResult", "Detection", "DetectionError", "FitResult", "Yuv420Corrector", "MODELS",
    "Model", "PAPER_START", "PAPER_TRUE", "SLOT_ORDER", "StageResult", "correct", "correct_yuv420", "detect",
    "ffmpeg_maps", "fit", "geometry", "get_model", "grid_points", "paper_case", "random_case", "remap_maps", "stmap",
    "write_ffmpeg_maps", "write_opencv_maps", "write_stmap", "UncertaintyMap", "position_covariance", "position_sigma",
    "uncertainty_map", "CalibrationDiff", "compare_calibrations", "from_opencv", "read_opencv_file", "to_opencv", "write_opencv_file",
]
