"""Mesh files from a notebook's upload button: the bytes a browser sent, saved as a file poclab can read.

``ipywidgets.FileUpload(accept=MESH_ACCEPT)`` hands its ``value`` over as a tuple of dicts with ``name`` and
``content`` (bytes or a memoryview). :func:`save_upload` writes the latest one into a directory, atomically (a
temporary file in the same directory, then a rename), under its own base name, so
:func:`poclab.complete.shape_input.load_shape_grid` can read it like any other path.
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from pathlib import Path

from poclab.atomic import atomic_write
from poclab.errors import MeshError
from poclab.geometry.mesh_io import MESH_FORMATS

MESH_ACCEPT = ",".join(MESH_FORMATS)  # the FileUpload ``accept`` string: ".obj,.ply,.stl,.off,.glb"


def save_upload(value: Sequence[Mapping], directory: str | os.PathLike) -> Path:
    """Write the last uploaded file of ``value`` (a FileUpload's value) into ``directory``; returns its path.

    Raises:
        MeshError: nothing was uploaded, the file has no mesh extension, or ``directory`` does not exist.
    """
    if not value:
        raise MeshError("no file uploaded yet; click the upload button and choose a mesh file first")
    upload = value[-1]
    name = Path(str(upload.get("name", ""))).name  # base name only: an upload never writes outside `directory`
    if Path(name).suffix.lower() not in MESH_FORMATS:
        raise MeshError(f"uploaded file {name!r} is not a mesh file; upload one of {', '.join(MESH_FORMATS)}")
    directory = Path(directory)
    if not directory.is_dir():
        raise MeshError(f"upload directory {directory} does not exist; create it first")
    path = directory / name
    return atomic_write(path, lambda handle: handle.write(bytes(upload["content"])))
