"""Import the P-VAE and SLT checkpoints of the authors' public code into poclab checkpoints of the ``paper`` preset.

The authors' code (https://github.com/cgtuebingen/poc-slt, PyTorch Lightning) saves Lightning checkpoints: a dict
whose ``state_dict`` holds the weights under the attribute names of their LightningModules, and whose
``hyper_parameters`` repeat their command-line settings. This module reads such a file without running code
(``torch.load(weights_only=True)``), checks every tensor name and shape against the layout their code gives the
paper preset, renames and rearranges the tensors into poclab's modules and writes a poclab checkpoint with
:func:`~poclab.models.checkpoint.save_checkpoint`. Their code is GPL-licensed; only facts about it (names, shapes,
layer order, the positional encoding) are used here, described in ``docs/import_weights.md``.

The mapping is a table: :func:`slt_layout` and :func:`pvae_layout` list their names and shapes for a
configuration, :func:`map_slt` and :func:`map_pvae` give poclab's tensors. Any difference between a file and the
layout is one :class:`~poclab.errors.CheckpointError` line naming the first key or shape that does not fit.

SLT. Their transformer is a ``torch.nn.TransformerEncoder`` of post-LayerNorm layers (``norm_first=False``) with a
final LayerNorm, so the imported SLT is the paper preset with ``slt.norm_first=False`` (:func:`authors_config`);
every other size agrees. Their input is ``[positional encoding, token map]``, poclab's ``[token map, positional
encoding]``, and their positional encoding interleaves sin and cos channels where poclab's puts all sines first:
both are a reordering of the columns of the first linear map, done exactly. Where the token size is no multiple of
6 the two encodings keep a few different channels of the lowest frequencies; a kept channel of theirs that poclab
lacks is nearly constant over the 4 x 4 x 4 grid and goes into the bias (at the paper's 4096 channels the residual
is below 1e-7; a configuration where it would exceed 1e-6 is refused).

P-VAE. Their encoder and decoder differ from poclab's defaults in four ways, which :func:`authors_config` selects
(:data:`~poclab.models.config.AUTHORS_PVAE`): a downsampling max-pool of kernel 3 and padding 1; a decoder whose
transposed convolution reads the output of the layer's conv and BatchNorm rather than the layer's input; no
BatchNorm in the last decoder layer; and latents read position by position (their code reshapes the encoder's
output that way before the decoder and the SLT see it). :func:`map_pvae` then maps every tensor, the conv biases
folded into the BatchNorm statistics.
"""

from poclab.models.import_weights.layout import (  # noqa: F401  (the public names of the two modules)
    AUTHORS_REPOSITORY,
    KINDS,
    BN_EPS,
    POSITION_TOLERANCE,
    WRAPPER_PREFIXES,
    IGNORED,
    INV_FREQ_KEY,
    HYPER_PARAMETERS,
    authors_config,
    read_authors_file,
    strip_prefixes,
    pvae_layout,
    slt_layout,
    check_layout,
    check_hyper_parameters,
)
from poclab.models.import_weights.mapping import (  # noqa: F401
    map_slt,
    map_pvae,
    import_weights,
)
