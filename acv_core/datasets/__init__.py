"""Stereo data: synthetic scenes, textures, image and disparity files and the pairs of
evaluation datasets."""
