"""From camera videos to marker pose observations (docs/architecture.md, stage ``vision``).

- :mod:`~gaitsam.vision.camera`: intrinsics, ChArUco calibration, OpenCV YAML files;
- :mod:`~gaitsam.vision.world`: the floor marker defines R0; camera extrinsics with uncertainty;
- :mod:`~gaitsam.vision.detect`: ArUco detection, both IPPE_SQUARE poses, bracelet id map;
- :mod:`~gaitsam.vision.video`: decoding, timestamps, dropped frames, truncated files;
- :mod:`~gaitsam.vision.fusion`: every camera's observations into the session's marker stream;
- :mod:`~gaitsam.vision.render`: synthetic images and videos of markers with known poses;
- :mod:`~gaitsam.vision.wand`: calibration wand, pivot calibration, tip in R0.
"""

from gaitsam.vision.camera import Camera, CameraCalibrator, CharucoBoardSpec
from gaitsam.vision.detect import BraceletMap, MarkerDetection, MarkerDetector
from gaitsam.vision.dictionary import VisionError, get_dictionary
from gaitsam.vision.fusion import MARKER_STREAM_COLUMNS, MarkerStreamFusion, read_marker_csv
from gaitsam.vision.render import VideoWriter, render_markers
from gaitsam.vision.video import Frame, VideoReader, VideoWarning
from gaitsam.vision.wand import PivotCalibration, WandTracker, wand_tip_positions
from gaitsam.vision.world import R0_R_FLOOR_MARKER, WorldFrameEstimator

__all__ = [
    "MARKER_STREAM_COLUMNS",
    "R0_R_FLOOR_MARKER",
    "BraceletMap",
    "Camera",
    "CameraCalibrator",
    "CharucoBoardSpec",
    "Frame",
    "MarkerDetection",
    "MarkerDetector",
    "MarkerStreamFusion",
    "PivotCalibration",
    "VideoReader",
    "VideoWarning",
    "VideoWriter",
    "VisionError",
    "WandTracker",
    "WorldFrameEstimator",
    "get_dictionary",
    "read_marker_csv",
    "render_markers",
    "wand_tip_positions",
]
