"""Image files as the estimator takes them: 8-bit BGR, whatever the file held (grey, RGBA, 16-bit).

Every way a file can fail to be an image (missing, a folder, empty, truncated, a header claiming
more pixels than OpenCV will allocate) is one ImageError naming the file.
"""

from __future__ import annotations

import re
from pathlib import Path

import cv2
import numpy as np


class ImageError(ValueError):
    """The file is not an image OpenCV can read."""


def read_image(path: Path) -> np.ndarray:
    """The image at `path` as (height, width, 3) uint8 BGR."""
    path = Path(path)
    if not path.is_file():
        raise ImageError(f"{path}: cannot read image (no such file)")
    try:
        image = cv2.imread(str(path), cv2.IMREAD_COLOR)
    except cv2.error as err:  # e.g. a header declaring more than CV_IO_MAX_IMAGE_PIXELS
        reason = " ".join(str(err).split())
        if "CV_IO_MAX_IMAGE_PIXELS" in reason:
            raise ImageError(f"{path}: the header declares more pixels than OpenCV reads "
                             f"(CV_IO_MAX_IMAGE_PIXELS)") from None
        raise ImageError(f"{path}: cannot read image ({re.sub(r'^OpenCV[^:]*:[0-9]+: ', '', reason)})") from None
    if image is None:
        raise ImageError(f"{path}: cannot read image (empty, truncated or not an image format OpenCV knows)")
    return image
