"""A camera on Zenoh, as `fidex sim` and `fidex serve --publish-frames` publish one and
`fidex serve --camera-source zenoh` and `fidex calibrate --sweep` read it (docs/protocol.md).

Raw BGR8 frames on `fidex/<robot>/camera/image` with an ImageHeader attachment (dropped rather than
queued for a slow subscriber: the camera never stalls), the intrinsics answered on
`fidex/<robot>/camera/info`, and the liveliness token `fidex/<robot>/alive/camera` while it is up.
A named camera, one of several (`fidex sim --cameras N`), has the same under
`fidex/<robot>/camera/<name>/` and holds `fidex/<robot>/alive/camera-<name>`.
"""

from __future__ import annotations

import contextlib

import numpy as np
import zenoh

from fidex_graph.vision.camera import CameraIntrinsics
from fidex.service import protocol
from fidex.service.protocol import CameraInfoMessage, ImageHeader


class ZenohCamera:
    """`robot`'s camera with intrinsics `camera` on an open Zenoh session; `close()` undeclares it.
    `name`: the camera's, when it is one of several (None: the robot's one camera)."""

    def __init__(self, session: zenoh.Session, robot: str, camera: CameraIntrinsics, name: str | None = None):
        self._robot = robot
        self._name = name
        self.frames = 0
        self._info = CameraInfoMessage(robot, camera.width, camera.height, camera.camera_matrix,
                                       camera.distortion).to_json()
        with contextlib.ExitStack() as declared:
            def declare(entity):
                declared.callback(entity.undeclare)
                return entity

            self._images = declare(session.declare_publisher(
                protocol.camera_image_key(robot, name), encoding=protocol.image_encoding(),
                congestion_control=zenoh.CongestionControl.DROP))
            declare(session.declare_queryable(protocol.camera_info_key(robot, name), self._answer_info, complete=True))
            declare(session.liveliness().declare_token(protocol.camera_alive_key(robot, name)))
            self._declared = declared.pop_all()

    def publish(self, image: np.ndarray, stamp: float) -> None:
        """One BGR8 frame (height, width, 3) captured at `stamp` (UNIX s)."""
        header = ImageHeader(self._robot, stamp, self.frames, image.shape[1], image.shape[0])
        self._images.put(np.ascontiguousarray(image).tobytes(), attachment=header.to_json())
        self.frames += 1

    def close(self) -> None:
        self._declared.close()

    def _answer_info(self, query: zenoh.Query) -> None:
        query.reply(protocol.camera_info_key(self._robot, self._name), self._info, encoding=protocol.encoding(CameraInfoMessage))
