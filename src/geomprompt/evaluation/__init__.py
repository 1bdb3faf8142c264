"""Evaluation: metrics, the official inference protocols, depth sources, sweeps."""
