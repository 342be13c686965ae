"""Interactive views (pythreejs, ipywidgets): meshes, slices, tile grids, points, paths, pickers."""
