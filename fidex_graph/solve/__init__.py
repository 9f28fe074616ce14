"""From factors to an estimate: the solves, and the pipelines that run images through them.

The last arrow of the data flow (frame factors → solves → estimate), through five entry points:
`estimate_frame` solves one image on its own (`estimate_views`: several cameras' images of one
instant in one graph); `FixedLagTracker` keeps a window of recent frames,
one iSAM2 update a frame (what `fidex serve` runs); `solve_batch` solves every frame of a
recording in one graph; `EpisodeSmoother` makes the tracker's causal pass over a recording and
then the batch solve, in windows when it is long (`fidex smooth`); `fit_motor_map` turns a
recording's raw servo readings into angles. `FramePipeline` and `TrackingPipeline` run images
through detection and a solve, and `frame_json` reports an estimate. Imports every layer below
(model, vision, graph); nothing imports it but the tools and the service.
"""

from fidex_graph.graph.reading_model import ReadingModel
from fidex_graph.solve.batch import BatchFrame
from fidex_graph.solve.batch import solve as solve_batch
from fidex_graph.solve.cameras import CameraEstimate, CameraView
from fidex_graph.solve.estimator import FrameEstimate, estimate_frame, estimate_views
from fidex_graph.solve.motor_map import JointMap
from fidex_graph.solve.motor_map import fit as fit_motor_map
from fidex_graph.solve.pipeline import FramePipeline, TrackingPipeline
from fidex_graph.solve.report import frame_json
from fidex_graph.solve.smoothing import EpisodeSmoother
from fidex_graph.solve.tracker import FixedLagTracker

__all__ = ["BatchFrame", "CameraEstimate", "CameraView", "EpisodeSmoother", "FixedLagTracker", "FrameEstimate", "FramePipeline", "JointMap",
           "ReadingModel", "TrackingPipeline", "estimate_frame", "estimate_views", "fit_motor_map", "frame_json", "solve_batch"]
