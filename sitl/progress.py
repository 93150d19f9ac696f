"""Progress on a console: one line rewritten in place on a terminal, a plain line now and then otherwise.

On a terminal (``isatty``) a carriage return redraws the line (at most every ``redraw`` seconds);
into a file or a pipe (a CI log, ``> bench.log``, a test's captured stderr) every frame would
become a line of its own, hundreds of them, so there a plain line is written at most every
``every`` seconds, and the final state always.
"""

from __future__ import annotations

import sys
import time
from typing import Callable, TextIO

#: Seconds between plain lines when the stream is not a terminal.
PLAIN_EVERY_S = 5.0
#: Seconds between redraws on a terminal (a redraw per call would cost more than the work shown).
REDRAW_S = 0.1


def is_terminal(stream: TextIO) -> bool:
    isatty = getattr(stream, "isatty", None)
    try:
        return bool(isatty and isatty())
    except ValueError:             # a closed stream
        return False


class ProgressLine:
    """``update(text)`` shows the progress now, ``finish(text)`` its end on a line of its own, and
    ``message(text)`` a line of its own in between (the progress line is redrawn after it).

    stream: default stderr; terminal: whether to rewrite in place (default ``stream.isatty()``);
    enabled False: nothing is written (a ``--quiet`` option).
    """

    def __init__(self, stream: TextIO | None = None, every: float = PLAIN_EVERY_S, redraw: float = REDRAW_S,
                 enabled: bool = True, terminal: bool | None = None,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.stream = stream if stream is not None else sys.stderr
        self.terminal = is_terminal(self.stream) if terminal is None else terminal
        self.every = every
        self.redraw = redraw
        self.enabled = enabled
        self.clock = clock
        self._last_write: float | None = None
        self._width = 0                # characters of the line now shown (terminal), to blank its rest
        self._last_text = ""

    def update(self, text: str, force: bool = False) -> None:
        """Show ``text`` as the progress now (skipped when the last write is too recent, unless ``force``)."""
        if not self.enabled:
            return
        now = self.clock()
        self._last_text = text
        interval = self.redraw if self.terminal else self.every
        if not force and self._last_write is not None and now - self._last_write < interval:
            return
        self._last_write = now
        if self.terminal:
            self._draw(text)
        else:
            self.stream.write(text + "\n")
        self.stream.flush()

    def message(self, text: str) -> None:
        """A line of its own (an event, a warning) that stays; on a terminal the progress line follows it."""
        if not self.enabled:
            return
        if self.terminal and self._width:
            self._draw(text)
            self.stream.write("\n")
            self._width = 0
            self._draw(self._last_text)
        else:
            self.stream.write(text + "\n")
        self.stream.flush()

    def finish(self, text: str | None = None) -> None:
        """The final state (``text``, else the last update's) on a line of its own, always written."""
        if not self.enabled:
            return
        text = self._last_text if text is None else text
        if self.terminal:
            if text or self._width:
                self._draw(text)
                self.stream.write("\n")
            self._width = 0
        elif text:
            self.stream.write(text + "\n")
        self._last_write = self.clock()
        self.stream.flush()

    def _draw(self, text: str) -> None:
        # Spaces over the rest of a longer previous line (no terminal escape codes needed).
        self.stream.write("\r" + text + " " * max(0, self._width - len(text)))
        self._width = len(text)
