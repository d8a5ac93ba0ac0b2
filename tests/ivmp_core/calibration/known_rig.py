"""The known rig of the calibration tests (not a test module): image size, both cameras'
intrinsics (OpenCV K and k1 k2 p1 p2 k3) and assistant_from_main (R, t mm)."""

from __future__ import annotations

import cv2
import numpy as np

SIZE = (1280, 960)
K_MAIN = np.array([[1500.0, 0, 643.2], [0, 1498.0, 478.9], [0, 0, 1]])
D_MAIN = np.array([-0.12, 0.08, 4e-4, -3e-4, 0.0])
K_ASSI = np.array([[1520.0, 0, 631.7], [0, 1523.0, 485.1], [0, 0, 1]])
D_ASSI = np.array([-0.09, 0.05, -2e-4, 5e-4, 0.0])
R_RIG = cv2.Rodrigues(np.array([0.01, -0.12, 0.005]))[0]
T_RIG = np.array([-200.0, 1.5, 12.0])
