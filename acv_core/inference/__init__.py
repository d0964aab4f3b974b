"""Running a network on images: the session, weights I/O, the inference rewrites, OpenCV
SGBM and the SGBM fusion."""
