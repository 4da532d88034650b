"""Perception: the head camera, its stereo noise, and the point-cloud segmenter."""
