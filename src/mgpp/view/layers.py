"""The layers `mgpp view` draws, each with a checkbox on the page; light, so `mgpp --help` lists them
without importing the viewer."""

# What can be shown, each with a checkbox, and whether it starts shown
LAYERS: dict[str, bool] = {
    "points": True,  # the fused point cloud
    "voxels": False,  # the occupied voxels of the agent's grid
    "cameras": True,  # the six camera frusta with their images
    "targets": True,  # the next action's targets (the expert's, or the rollout's executed ones)
    "now": True,  # the grippers where they are
    "path": True,  # every step's targets; a rollout's moves coloured by outcome
    "gaussians": True,  # the agent's Gaussians (with --checkpoint)
    "leader": False,  # the leader's predicted next-keyframe Gaussians
    "follower": False,  # the follower's (both arms moved)
    "heat": True,  # each arm's translation heatmap, thresholded
    "decoded": True,  # the targets the decoding picks
}
