"""Readers and writers: videos and frame folders, COLMAP text models, PLY, JSON. Atomic writes."""
