"""Flatness evaluation (paper Eqs. 8-18): least squares, exact minimum zone, and DE-PSO.

Exposes `evaluation.evaluate_flatness` and its parts: plane fit, convex hull, minimum zone, DE-PSO."""
