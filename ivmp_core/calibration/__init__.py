"""Binocular calibration: board and dot-plate detection, Zhang calibration of both cameras, rig quality.

Exposes `binocular.calibrate_rig`, `board.detect_board`, `dot_lattice`, `rig_quality`."""
