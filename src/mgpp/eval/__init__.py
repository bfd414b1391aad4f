"""Evaluation and visual reports: closed-loop rollouts, success rates, render grids, comparisons."""
