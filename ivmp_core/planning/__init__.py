"""Path planning (paper section 3.1): stations, attitudes and route of the mobile platform.

Exposes `path_plan` (`plan_stations`, `planned_pose`)."""
