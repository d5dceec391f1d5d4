"""Photogrammetry and geometry: pure functions on arrays, no device or network I/O."""
