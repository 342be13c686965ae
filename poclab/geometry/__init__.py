"""Geometry layer: grids, meshes, SDFs, tiles, marching cubes and metrics. Imports numpy-side libraries only."""
