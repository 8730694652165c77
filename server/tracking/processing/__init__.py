"""The tracking core's processing modules: detector output in, smoothed points and channels out.

Each module does one job (pure numpy/python, no I/O):

- ``config``       ProcessingConfig (pydantic) - every tunable;
- ``fixation``     dropout hold with decaying confidence, expiry, jump rejection;
- ``filters``      smoothing: One-Euro (default, real timestamps, face-size normalised speed)
                   and the paper's memory buffer (moving average of N); per point in pixels;
- ``face_frame``   relative positions: face-aligned frame (origin between pupils, roll removed,
                   unit = inter-pupil distance);
- ``gaze``         horizontal gaze per eye (eye corners, else eye-ROI centre);
- ``neutral``      the neutral face (population average, calibration);
- ``channels``     the protocol channels from features and the neutral;
- ``confidence``   per-point and overall confidence;
- ``postprocessor`` PostProcessor, which chains them per frame.
"""

from server.tracking.processing.channels import channels_from_features, measure_features
from server.tracking.processing.confidence import CORE_POINTS, overall_confidence
from server.tracking.processing.config import ProcessingConfig
from server.tracking.processing.face_frame import FaceFrame, face_frame, relative_positions
from server.tracking.processing.filters import BufferFilter, NoFilter, OneEuroFilter, make_filter
from server.tracking.processing.fixation import Fixation
from server.tracking.processing.neutral import POPULATION_NEUTRAL, Neutral, population_neutral
from server.tracking.processing.postprocessor import PostProcessor

__all__ = [
    "BufferFilter", "CORE_POINTS", "FaceFrame", "Fixation", "Neutral", "NoFilter", "OneEuroFilter",
    "POPULATION_NEUTRAL", "PostProcessor", "ProcessingConfig", "channels_from_features", "face_frame",
    "make_filter", "measure_features", "overall_confidence", "population_neutral", "relative_positions",
]
