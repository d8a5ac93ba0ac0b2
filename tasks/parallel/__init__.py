"""Parallel work of the stages: per-item work on the flow's task runner (`fan_out`) and the CPU-bound
bodies handed to worker processes (`compute_pool`)."""
