"""Ctrl-C (SIGINT) or SIGTERM during training: finish the step, write a checkpoint, then stop as the signal asks.

Without this, an interrupt lands wherever the program happens to be (often inside ``loss.backward()``) and loses
every step since the last periodic checkpoint: up to ``checkpoint_every - 1`` of them. With it, the training loop
sees the request between steps, saves a checkpoint of the steps completed so far (which ``--resume`` continues
exactly, see :mod:`poclab.train.engine`), and then the signal is delivered again to whatever handled it before
(Python's ``KeyboardInterrupt``, the CLI's SIGTERM handler, Jupyter's interrupt). A second signal while the step
finishes is not held back: it interrupts at once, as usual.

Signal handlers belong to the main thread; elsewhere (a training started from a worker thread) the request is a
no-op and signals behave as they always do. A signal that is ignored (``SIG_IGN``, e.g. SIGINT of a job that a
script started with ``&``) stays ignored. The second signal may be of either kind, so a launcher that signals each
process twice (a scheduler's cancel that the process launcher forwards once more) stops it at once, without the
checkpoint: stop such runs with ``--max-minutes``, or send one signal.
"""

from __future__ import annotations

import signal
import sys
import threading
from types import FrameType

SIGNALS = (signal.SIGINT, signal.SIGTERM)


class StopRequest:
    """A context manager that turns the first SIGINT/SIGTERM into a flag, :attr:`requested`, for the loop to read.

    On leaving the block the previous handlers come back, and a signal that was caught is raised again with
    :func:`signal.raise_signal`, so that the caller stops exactly as it would have, only after the checkpoint.
    """

    def __init__(self) -> None:
        self.signum: int | None = None
        self._previous: dict[int, object] = {}

    @property
    def requested(self) -> bool:
        return self.signum is not None

    def __enter__(self) -> "StopRequest":
        if threading.current_thread() is threading.main_thread():
            self._previous = {s: signal.signal(s, self._catch) for s in SIGNALS
                              if signal.getsignal(s) is not signal.SIG_IGN}
        return self

    def cancel(self) -> None:
        """Forget a request that came too late to matter (the run had just finished): nothing is raised on exit."""
        self.signum = None

    def _catch(self, signum: int, frame: FrameType | None) -> None:
        self.signum = signum
        self._restore()  # a second signal acts at once
        try:
            print(f"\n{signal.Signals(signum).name}: finishing this step and writing a checkpoint; send it again to "
                  "stop at once", file=sys.stderr, flush=True)
        except (OSError, ValueError, RuntimeError):  # stderr closed, a broken pipe, a write it interrupted
            pass

    def _restore(self) -> None:
        for s, handler in self._previous.items():
            signal.signal(s, signal.SIG_DFL if handler is None else handler)  # None: a handler set outside Python
        self._previous = {}

    def __exit__(self, exc_type, exc, traceback) -> None:
        self._restore()
        if self.signum is not None and exc_type is None:
            signal.raise_signal(self.signum)  # now handled by the previous handler: stop as the caller would have
