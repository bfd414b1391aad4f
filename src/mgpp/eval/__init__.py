"""Evaluation and visual reports: pictures of what the agent sees and predicts."""
