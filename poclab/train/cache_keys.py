"""Names of the on-disk caches: a hash of exactly the inputs a cache was built from.

The tile bank, the latent cache and the truth-tile cache each live in a file or folder named by
:func:`cache_key` of their inputs, one of which is always :func:`dataset_fingerprint` of the shapes; another data
set, checkpoint or setting therefore gets another cache instead of silently reusing a stale one. Checkpoints also
record the fingerprint of their training shapes, so an evaluation can tell whether its retrieval pool is the set the
model learned from.
"""

from __future__ import annotations

import hashlib
import json
from typing import Sequence

import numpy as np


def dataset_fingerprint(records: Sequence) -> str:
    """SHA-256 over every record's id, SDF and mesh bytes: changes whenever the data changes."""
    digest = hashlib.sha256()
    for record in records:
        digest.update(str(record.id).encode())
        for array in (record.sdf, record.vertices, record.faces):
            digest.update(np.ascontiguousarray(array).tobytes())
    return digest.hexdigest()


def cache_key(identity: dict, sort_keys: bool = True) -> str:
    """16 hex digits of the SHA-256 of ``identity`` as JSON: the name of a cache built from exactly these inputs.

    ``sort_keys=False`` hashes the keys in insertion order, which is how the latent cache has always named its
    files; changing that would rebuild every existing latent cache (one P-VAE encoding of every shape).
    """
    return hashlib.sha256(json.dumps(identity, sort_keys=sort_keys).encode()).hexdigest()[:16]
