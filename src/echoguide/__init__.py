"""echoguide: real-time 3D-ultrasound guidance for beating-heart intracardiac surgery."""

from echoguide.volume import Volume

__all__ = ["Volume", "__version__"]
__version__ = "0.1.0"
