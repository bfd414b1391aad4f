"""`mgpp view`: an interactive 3D viewer (viser, in a browser) of an episode, a checkpoint's Gaussians and
decisions on it, or an evaluation rollout's trace. The last stage: it reads data, models, train (checkpoints)
and eval (traces, the live-observation batch).

    source.py   the timeline: a stored episode's keyframe steps, or a trace replayed through the executor
    agent.py    a checkpoint on each step: Gaussians, predicted next Gaussians, heatmaps, decoded targets
    content.py  numpy geometry of what is drawn (point cloud, voxels, splat covariances, gripper glyphs)
    server.py   the viser scene, its GUI controls and the serving loop
"""
