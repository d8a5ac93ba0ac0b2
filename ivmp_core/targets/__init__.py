"""Target extraction: retro-reflective dot centres with sub-pixel ellipse fits and AICON-style code rings.

Exposes `detection.extract_targets` / `detect_targets` (the entry points; colour to grey in
`grey_image`) and their parts: candidates, edges, ellipse fit, measurement, codes."""
