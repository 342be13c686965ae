"""poclab: partial object completion with SDF latent transformers, CPU-first.

Layers import downwards only: ``poclab.geometry`` (grids, meshes, SDFs, tiles, metrics) under ``poclab.models``
(P-VAE, SLT, masks) under the pipelines ``poclab.train``, ``poclab.complete`` and ``poclab.evaluate`` under
``poclab.widgets``.
``poclab.data`` (the embedded data set) sits beside geometry. Importing poclab does not import torch.
"""

__version__ = "0.1.0"

from poclab.errors import (  # noqa: F401
    CheckpointError,
    DatasetError,
    MaskError,
    MeshError,
    PoclabError,
    ResolutionError,
    SDFError,
)
from poclab.geometry import sdf  # noqa: F401  (so that `poclab.sdf.mesh_to_sdf` works as a short name)
