"""A dependency-free progress bar for long CLI runs: frames done, rate, ETA, on one self-rewriting line.

Quiet unless the stream is a terminal (so logs and pipes stay clean). Redrawn at most 10 times a second.
"""

from __future__ import annotations

import sys
import time

__all__ = ["Progress"]


def _fmt_time(s: float) -> str:
    if not (s >= 0) or s == float("inf"):
        return "--:--"
    s = int(round(s))
    h, rem = divmod(s, 3600)
    m, s = divmod(rem, 60)
    return f"{h}:{m:02d}:{s:02d}" if h else f"{m:02d}:{s:02d}"


class Progress:
    """``Progress(total, desc)``; ``update(n=1)``; ``close()``. A context manager.

    ``total`` may be None (unknown length: no bar, no ETA). ``enabled``: None = only when ``stream`` is a
    terminal.
    """

    def __init__(self, total: int | None = None, desc: str = "", unit: str = "frames", stream=None,
                 enabled: bool | None = None, width: int = 28):
        self.stream = stream if stream is not None else sys.stderr
        if enabled is None:
            try:
                enabled = self.stream.isatty()
            except (AttributeError, ValueError):
                enabled = False
        self.enabled = bool(enabled)
        self.total = total if total and total > 0 else None
        self.desc = desc
        self.unit = unit
        self.width = width
        self.n = 0
        self.start = time.perf_counter()
        self._last_draw = 0.0
        self._last_len = 0
        self._closed = False

    @property
    def rate(self) -> float:
        dt = time.perf_counter() - self.start
        return self.n / dt if dt > 0 else 0.0

    def line(self) -> str:
        rate = self.rate
        parts = [self.desc] if self.desc else []
        if self.total:
            frac = min(1.0, self.n / self.total)
            fill = int(round(frac * self.width))
            parts.append(f"[{'#' * fill}{'.' * (self.width - fill)}] {self.n}/{self.total} {self.unit}")
            eta = (self.total - self.n) / rate if rate > 0 else float("inf")
            parts.append(f"{rate:.1f} {self.unit}/s  ETA {_fmt_time(eta)}")
        else:
            parts.append(f"{self.n} {self.unit}  {rate:.1f} {self.unit}/s  "
                         f"elapsed {_fmt_time(time.perf_counter() - self.start)}")
        return "  ".join(parts)

    def update(self, n: int = 1) -> None:
        self.n += n
        if not self.enabled:
            return
        now = time.perf_counter()
        if now - self._last_draw >= 0.1 or (self.total and self.n >= self.total):
            self._draw()
            self._last_draw = now

    def _draw(self) -> None:
        s = self.line()
        pad = max(0, self._last_len - len(s))
        try:
            self.stream.write("\r" + s + " " * pad)
            self.stream.flush()
        except (OSError, ValueError):
            self.enabled = False
        self._last_len = len(s)

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        if self.enabled:
            self._draw()
            try:
                self.stream.write("\n")
                self.stream.flush()
            except (OSError, ValueError):
                pass

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
