"""mgpp: ManiGaussian++ re-implemented on MuJoCo/robosuite.

Subpackages follow the data flow: ``sim`` (benchmark) -> ``data`` (episodes on disk) -> ...
"""

__version__ = "0.1.0"
