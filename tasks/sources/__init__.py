"""Files from outside the store that stages read: images (replayed, paired by name or EXIF time),
a rig calibration file, an imported point file, an AICON project's files."""
