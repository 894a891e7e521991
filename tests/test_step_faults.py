"""A step's failures as one line and as a fault, never a crash: the errors helper."""

from __future__ import annotations

import pytest

from memvln_edge.errors import MemVLNError, one_line


class Broken(Exception):
    def __str__(self):
        raise RuntimeError("no message")


@pytest.mark.parametrize(
    ("exc", "text"),
    [
        (RuntimeError(""), "RuntimeError"),  # str(exc).splitlines()[0] raised IndexError here
        (ValueError("\n\n  second line\nthird"), "ValueError: second line"),
        (MemVLNError("a   b\nc"), "a b c"),
        (Broken(), "Broken"),
        (OSError("x" * 500), "OSError: " + "x" * 288 + "..."),
    ],
)
def test_an_exception_is_one_line_whatever_its_message(exc, text):
    assert one_line(exc) == text and "\n" not in one_line(exc) and len(one_line(exc)) <= 300
