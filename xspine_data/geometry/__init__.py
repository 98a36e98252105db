"""Geometry: grids and resampling, meshes, poses."""
