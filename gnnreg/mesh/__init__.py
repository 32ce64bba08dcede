"""Mesh operations: surfaces from masks, smoothing, normals, adjacency, curvature, decimation, I/O,
and the coordinate frames every other layer uses."""
