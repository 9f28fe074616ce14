"""From board observations to factors: the GTSAM graphs of one image and of a recording.

The second arrow of the data flow (board observations → frame factors): `keys` names every
variable, `factors` holds the per-image factors (corner reprojection, board pose priors, joint
limits) each beside its Jacobians, `frame_graph` adds what one image contributes to any graph,
`reading_model` is how every solve reads the servos (offset, gear play, the side of the play from
the readings), `temporal_factors` ties a recording's frames together (motion), and
`initialisation` gives the per-frame solve its starting points. The estimator's and tracker's
settings (`EstimatorConfig`, `TrackerConfig`: every sigma with its unit), the windowed iSAM2
smoother, marginals of long recordings and the Cramér-Rao bound live here too. Imports numpy,
GTSAM, and the model and vision layers; never a solve.
"""

from fidex_graph.graph.config import EstimatorConfig, TrackerConfig
from fidex_graph.graph.crlb import corner_crlb
from fidex_graph.graph.frame_graph import CornerFormulation, FrameKeys, ImageData, PosePriorFormulation
from fidex_graph.graph.initialisation import InitialGuess, kinematic_guesses
from fidex_graph.graph.window_smoother import WindowSmoother

__all__ = ["CornerFormulation", "EstimatorConfig", "FrameKeys", "ImageData", "InitialGuess", "PosePriorFormulation",
           "TrackerConfig", "WindowSmoother", "corner_crlb", "kinematic_guesses"]
