"""Robot recordings: read CSV, Parquet and ROS 2 bags, clean them, run an estimator offline.

``read_table`` (readers) -> ``prepare`` (clean: units, NaN rows, time stamps, saturation,
gaps and segments, resampling, rate estimation; a report by row) -> ``segment_result`` (the
estimator's own kernels on each segment, packaged as a ``SimulationResult``). The offline
identification built on them is :func:`rehabgp.experiments.identify.run_identify`; the policy
and the ``[recording]`` table are documented in ``docs/recordings.md``. ``read_motion``
(motion) turns recorded joint angles into an exercise reference (``docs/exercises.md``).
"""

from rehabgp.recordings.clean import Issue, PreparedRecording, Segment, prepare
from rehabgp.recordings.differentiate import SavitzkyGolay, angle_noise
from rehabgp.recordings.motion import RecordedMotion, read_motion
from rehabgp.recordings.readers import Table, read_table
from rehabgp.recordings.replay import estimate, segment_result
from rehabgp.recordings.spec import RecordingError, RecordingSpec, spec_from_table

__all__ = [
    "Issue",
    "PreparedRecording",
    "RecordedMotion",
    "RecordingError",
    "RecordingSpec",
    "SavitzkyGolay",
    "Segment",
    "Table",
    "angle_noise",
    "estimate",
    "prepare",
    "read_motion",
    "read_table",
    "segment_result",
    "spec_from_table",
]
