"""Plots (matplotlib). Never imported by the core."""
