"""The common shape of every poclab viewer: a plain Python object that displays as one ipywidget.

Viewers keep their ipywidgets/pythreejs objects as attributes (so tests and callbacks can reach the very buffers that
change) and expose the top one as :attr:`Viewer.widget`. Displaying a viewer shows that widget; its plain-text form
is one short deterministic line (``MeshViewer(1280 vertices, 2556 faces)``) instead of the widget's long trait dump,
so executed notebooks compare equal under nbval and stay readable where widgets do not render.
"""

from __future__ import annotations

from typing import Any


class Viewer:
    """Base class: subclasses set ``self.widget`` and override :meth:`__repr__` with a one-line summary."""

    widget: Any

    def _repr_mimebundle_(self, include=None, exclude=None) -> dict[str, Any]:
        bundle = self.widget._repr_mimebundle_(include=include, exclude=exclude)
        bundle["text/plain"] = repr(self)
        return bundle

    def __repr__(self) -> str:
        return f"{type(self).__name__}()"


class Row(Viewer):
    """Viewers or plain ipywidgets side by side (``vertical=False``) or stacked, shown as one widget."""

    def __init__(self, *items, vertical: bool = False):
        self.items = items
        children = [item.widget if isinstance(item, Viewer) else item for item in items]
        self.widget = ipywidgets_box(children, vertical)

    def __repr__(self) -> str:
        inner = ", ".join(repr(item) if isinstance(item, Viewer) else type(item).__name__ for item in self.items)
        return f"{type(self).__name__}({inner})"


def ipywidgets_box(children: list, vertical: bool):
    """An ipywidgets VBox or HBox of ``children`` (imported here so that importing this module stays cheap)."""
    import ipywidgets

    return ipywidgets.VBox(children) if vertical else ipywidgets.HBox(children)


def row(*items) -> Row:
    """``items`` (viewers or ipywidgets) side by side."""
    return Row(*items)


def column(*items) -> Row:
    """``items`` (viewers or ipywidgets) stacked top to bottom."""
    return Row(*items, vertical=True)
