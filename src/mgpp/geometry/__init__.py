"""Camera geometry and point clouds (back-projection of RGB-D views)."""
