"""mgpp: ManiGaussian++ re-implemented on MuJoCo/robosuite.

Subpackages follow the data flow: ``sim`` (benchmark) -> ``geometry`` (points, voxels, action bins) ->
``data`` (episodes on disk, training samples) -> ``render`` (Gaussian rasterizer) -> ``models`` (the
agent) -> ``train`` -> ``eval``; a module imports only its own or earlier stages (tests/test_layering.py).
"""

__version__ = "0.1.0"
