"""farnav: far-range optical navigation for spacecraft rendezvous.

Finds an uncooperative target among stars, hot pixels and noise in each camera frame and delivers
its line of sight in J2000 and the camera attitude, after Benninghoff et al., "A far range image
processing method for autonomous tracking of an uncooperative target" (DLR, PRISMA/ARGON).
"""

from .camera import Camera
from .errors import (CapacityError, ConfigError, CoreError, FarnavError, FrameError, InputError,
                     OutputError, SequenceError)

__version__ = "0.1.0"

__all__ = [
    "Camera", "CapacityError", "ConfigError", "CoreError", "FarnavError", "FrameError",
    "InputError", "OutputError", "SequenceError", "__version__",
]
