"""Photogrammetry (paper section 3.2): observations to 3D points with a rig-constrained bundle adjustment.

Exposes the initial reconstruction, uncoded-target matching, bundle adjustment, scale bars and covariance.
"""
