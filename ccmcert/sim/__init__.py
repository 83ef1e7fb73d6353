"""Closed-loop rollouts and their figures."""
