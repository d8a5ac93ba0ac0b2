"""Target extraction: retro-reflective dot centres with sub-pixel ellipse fits and AICON-style code rings.

Exposes `detection.detect_targets` (the entry point) and its parts: candidates, edges, ellipse fit, measurement, codes."""
