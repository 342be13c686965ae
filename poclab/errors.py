"""Exception types raised by poclab.

Every error a user can cause (a bad path, a broken mesh, a wrong resolution, a foreign checkpoint) is raised as a
subclass of :class:`PoclabError`, itself a :class:`ValueError`, with a one-line message that says what is wrong and
how to fix it. The command line prints that line and exits with status 2; it never shows a traceback for them.
"""


class PoclabError(ValueError):
    """Base class of every error poclab raises on bad input."""


class MeshError(PoclabError):
    """A mesh file is missing, unreadable, of an unknown format, empty or degenerate."""


class ResolutionError(PoclabError):
    """A grid resolution is not a positive multiple of the tile size (or a grid has the wrong shape)."""


class SDFError(PoclabError):
    """An SDF grid or file is malformed (wrong shape, NaN values, missing keys)."""


class DatasetError(PoclabError):
    """A data set directory is missing, incomplete or was built with other settings."""


class CheckpointError(PoclabError):
    """A checkpoint is missing, truncated, foreign, or was trained for another preset or resolution."""


class MaskError(PoclabError):
    """A tile mask has the wrong shape or an unknown task/strategy name was asked for."""


class ConfigError(PoclabError):
    """An unknown preset name, or a configuration whose parts do not fit together."""
