"""Progress reporting and cooperative cancellation for long engine work.

Long functions take a ``progress(fraction, message)`` callback and a
``cancelled()`` check, both plain callables (never Qt signals). They call
:meth:`Progress.step` at chunk or tile boundaries, which reports and raises
:class:`~core.errors.CancelledError` once the check returns true.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

from core.errors import CancelledError

ProgressCallback = Callable[[float, str], None]
CancelCheck = Callable[[], bool]


def _no_progress(fraction: float, message: str) -> None:
    """Discard a progress report."""


def _never_cancelled() -> bool:
    """Report that nobody asked to cancel."""
    return False


@dataclass(frozen=True)
class Progress:
    """A window ``[start, end]`` of the overall progress bar plus a cancel check.

    Parameters
    ----------
    callback : callable
        Receives ``(fraction, message)`` with ``fraction`` in [0, 1] overall.
    cancelled : callable
        Returns true when the job should stop.
    start, end : float
        The part of the overall range this object reports into.
    """

    callback: ProgressCallback = _no_progress
    cancelled: CancelCheck = _never_cancelled
    start: float = 0.0
    end: float = 1.0

    @classmethod
    def of(cls, progress: ProgressCallback | None = None,
           cancelled: CancelCheck | None = None) -> Progress:
        """Build from optional callables, substituting no-ops for ``None``."""
        return cls(progress or _no_progress, cancelled or _never_cancelled)

    def step(self, fraction: float, message: str) -> None:
        """Report ``fraction`` of this window done, then honour a cancel request."""
        fraction = min(max(fraction, 0.0), 1.0)
        self.callback(self.start + (self.end - self.start) * fraction, message)
        self.check()

    def check(self) -> None:
        """Raise :class:`CancelledError` if the cancel check says so."""
        if self.cancelled():
            raise CancelledError("cancelled by the user")

    def sub(self, start: float, end: float) -> Progress:
        """Return the sub-window ``[start, end]`` (fractions of this window)."""
        span = self.end - self.start
        return Progress(self.callback, self.cancelled,
                        self.start + span * start, self.start + span * end)
