"""Image files as the estimator takes them: 8-bit BGR, whatever the file held (grey, RGBA, 16-bit).

Every way a file can fail to be an image (missing, a folder, empty, truncated, a header claiming
more pixels than OpenCV will allocate) is one ImageError naming the file. The codecs' own
complaints (libpng and libjpeg write to the process's stderr) become part of that one message
instead of extra lines.
"""

from __future__ import annotations

import contextlib
import os
import re
import sys
import tempfile
from pathlib import Path

import cv2
import numpy as np


class ImageError(ValueError):
    """The file is not an image OpenCV can read."""


def read_image(path: Path) -> np.ndarray:
    """The image at `path` as (height, width, 3) uint8 BGR."""
    path = Path(path)
    if not path.is_file():
        raise ImageError(f"{path}: cannot read image ({'a folder' if path.is_dir() else 'no such file'})")
    with _stderr_captured() as said:
        try:
            image = cv2.imread(str(path), cv2.IMREAD_COLOR)
        except cv2.error as err:  # e.g. a header declaring more than CV_IO_MAX_IMAGE_PIXELS
            image, failure = None, " ".join(str(err).split())
        else:
            failure = None
    codec = "; ".join(line.strip() for line in said[0].splitlines() if line.strip())
    if failure is not None and "CV_IO_MAX_IMAGE_PIXELS" in failure:
        raise ImageError(f"{path}: the header declares more pixels than OpenCV reads (CV_IO_MAX_IMAGE_PIXELS)")
    if image is None:
        reason = codec or (re.sub(r"^OpenCV\([^)]*\) \S+:\d+: error: ", "", failure) if failure else
                           "empty, truncated or not an image format OpenCV knows")
        raise ImageError(f"{path}: cannot read image ({reason})")
    return image


@contextlib.contextmanager
def _stderr_captured():
    """What C libraries write to file descriptor 2 meanwhile, as said[0] once the block ends."""
    said = [""]
    try:
        saved = os.dup(2)
    except OSError:  # no stderr to redirect
        yield said
        return
    with tempfile.TemporaryFile() as sink:
        sys.stderr.flush()
        os.dup2(sink.fileno(), 2)
        try:
            yield said
        finally:
            os.dup2(saved, 2)
            os.close(saved)
            sink.seek(0)
            said[0] = sink.read(4096).decode(errors="replace")
