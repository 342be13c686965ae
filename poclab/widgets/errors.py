"""Show poclab's one-line error messages in a notebook instead of a traceback.

A notebook is a user interface: when a user types a wrong path or an unknown shape name, the cell should answer
with the same one line the command line prints (``poclab: error: ...``), not with forty lines of library internals.
Only :class:`poclab.errors.PoclabError` is caught; a genuine bug still shows its full traceback.
"""

from __future__ import annotations

import html
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass

from poclab.errors import PoclabError


@dataclass(frozen=True)
class ErrorLine:
    """A displayable one-line error: red text in a notebook, ``poclab: error: <message>`` as plain text."""

    message: str

    def __str__(self) -> str:
        return f"poclab: error: {self.message}"

    def _repr_mimebundle_(self, include=None, exclude=None) -> dict[str, str]:
        line = html.escape(str(self))
        return {"text/plain": str(self), "text/html": f'<pre style="color:#b00020;margin:0">{line}</pre>'}


@contextmanager
def show_errors() -> Iterator[None]:
    """Run the ``with`` body; if it raises a PoclabError, display its one-line message and carry on.

    Example::

        with show_errors():
            mesh = load_mesh("no/such/file.obj")   # shows "poclab: error: ..." and the cell ends normally
    """
    try:
        yield
    except PoclabError as error:
        from IPython.display import display

        display(ErrorLine(str(error)))
