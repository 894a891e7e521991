"""A scripted source for tests and fault injection: the script says what each read does.

Each item is one read: an ndarray is returned as the frame (unvalidated, so malformed frames
reach the control loop's ``validate_frame``); an exception instance is raised (``SourceTimeout``,
``SourceDisconnected``, ...); a zero-argument callable is called and its result treated the same
way (return a frame or an exception, or raise). After the last item every read raises SourceEnded.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterable, Iterator
from typing import Union

import numpy as np

from memvln_edge.errors import SourceError
from memvln_edge.sources.base import Frame, FrameSource, SourceEnded

ScriptItem = Union[np.ndarray, BaseException, Callable[[], "np.ndarray | BaseException"]]  # noqa: UP007


class ScriptedSource(FrameSource):
    """Plays ``items`` (any iterable, consumed lazily) one per read.

    ``Frame.index`` is the item's position in the script, so a fault consumes an index.
    ``live`` sets ``is_live`` for code that treats live sources differently; ``open_errors`` are
    raised by the first open() calls, one each (to script a failing reconnect).
    """

    def __init__(
        self,
        items: Iterable[ScriptItem],
        name: str = "scripted",
        live: bool = False,
        open_errors: Iterable[BaseException] = (),
    ) -> None:
        self._items = items
        self._open_errors = list(open_errors)
        self._name = name
        self.is_live = live
        self._iter: Iterator[ScriptItem] | None = None
        self._open = False
        self._position = 0
        self.opened = 0  # how many times open() took effect (reconnect tests count these)

    @property
    def name(self) -> str:
        return self._name

    def open(self) -> None:
        if self._open:
            return
        if self._open_errors:
            raise self._open_errors.pop(0)
        if self._iter is None:
            self._iter = iter(self._items)
        self._open = True
        self.opened += 1

    def read(self, timeout: float = 1.0) -> Frame:
        if not self._open or self._iter is None:
            raise SourceError(f"{self.name}: read() before open(); expected open() first")
        try:
            item = next(self._iter)
        except StopIteration:
            raise SourceEnded(self.name) from None
        index = self._position
        self._position += 1
        if callable(item) and not isinstance(item, BaseException):
            item = item()
        if isinstance(item, BaseException):
            raise item
        return Frame(item, index, time.monotonic())

    def close(self) -> None:
        # The position in the script survives close/open, so a reconnect resumes the script
        # like a device that comes back.
        self._open = False
