"""Single-slot mailbox: a receiver thread overwrites, the loop peeks.

Rebinding one attribute is atomic in CPython, so neither side locks or blocks;
the loop always sees either the previous or the newest value, never a torn one.
"""

from __future__ import annotations

from typing import Generic, TypeVar

T = TypeVar("T")


class Mailbox(Generic[T]):
    __slots__ = ("_value", "puts")

    def __init__(self) -> None:
        self._value: T | None = None
        self.puts = 0

    def put(self, value: T) -> None:
        self._value = value
        self.puts += 1

    def peek(self) -> T | None:
        return self._value

    def clear(self) -> None:
        self._value = None
