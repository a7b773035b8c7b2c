"""A dependency-free progress bar on stderr that appears only for steps longer than a second."""

from __future__ import annotations

import sys
import time


class Progress:
    """Text progress bar for a quantity that grows from 0 to ``total``.

    Nothing is drawn unless ``enabled`` is true, stderr is a terminal, and more than ``delay``
    seconds have passed, so short steps and redirected output stay clean.
    """

    def __init__(self, total: float, enabled: bool = True, label: str = "",
                 delay: float = 1.0, stream=None) -> None:
        self.total = float(total) if total > 0 else 1.0
        self.stream = sys.stderr if stream is None else stream
        isatty = getattr(self.stream, "isatty", lambda: False)()
        self.enabled = bool(enabled) and isatty
        self.label = label
        self.delay = delay
        self.start = time.perf_counter()
        self.drawn = False

    def update(self, value: float) -> None:
        """Report progress ``value`` (same unit as ``total``)."""
        if not self.enabled or time.perf_counter() - self.start < self.delay:
            return
        frac = min(max(value / self.total, 0.0), 1.0)
        width = 30
        filled = round(frac * width)
        bar = "#" * filled + "." * (width - filled)
        self.stream.write(f"\r{self.label} [{bar}] {100 * frac:5.1f}%")
        self.stream.flush()
        self.drawn = True

    def close(self) -> None:
        """Finish the line if anything was drawn."""
        if self.drawn:
            self.stream.write("\n")
            self.stream.flush()
