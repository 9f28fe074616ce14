"""The few places where OpenCV 4.x (4.9 on) and 5.x differ for fidex, in one module.

Everything else fidex calls (cv2.aruco.ArucoDetector, DetectorParameters and RefineParameters,
Board, generateImageMarker, solvePnPGeneric, solvePnPRefineLM, FileStorage, ...) has the same name
and signature on both lines; tests/test_opencv_compat.py pins the ones that differ.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager

import cv2



@contextmanager
def opencv_log_silenced() -> Iterator[None]:
    """OpenCV's own stderr logging off inside the block, restored after it.

    4.x has cv2.getLogLevel / cv2.setLogLevel (silent = 0); 5.x moved them to cv2.utils.logging.
    """
    logging = getattr(cv2.utils, "logging", None)
    get_level, set_level = (logging.getLogLevel, logging.setLogLevel) if logging else (cv2.getLogLevel, cv2.setLogLevel)
    silent = logging.LOG_LEVEL_SILENT if logging else 0
    level = get_level()
    set_level(silent)
    try:
        yield
    finally:
        set_level(level)
