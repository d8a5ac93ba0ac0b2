"""Camera and platform geometry: the pinhole + Brown camera model, the binocular rig, and the kinematic chain.

Exposes `camera_model` (intrinsics, `Rig`, project/undistort) and `kinematics` (poses, `world_from_rig`)."""
