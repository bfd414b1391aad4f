"""Camera geometry and point clouds (back-projection of RGB-D views)."""

from mgpp.geometry.voxel import voxelize

__all__ = ["voxelize"]
