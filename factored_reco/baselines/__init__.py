"""Baselines of the paper's experiments: Expert, Nearest Neighbor, Factored Batch RL."""
