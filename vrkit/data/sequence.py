"""Lazy frame sequences: what ``DatasetAdapter.frames`` returns."""

from __future__ import annotations

from typing import Callable, Sequence, overload

from vrkit.data.frame import Frame

__all__ = ["LazyFrames"]


class LazyFrames(Sequence[Frame]):
    """``len`` is free and ``[i]`` calls ``load(i)``: building the sequence does no work.

    Negative indices count from the end, a slice gives a list, and an index out of range raises
    ``IndexError``, as for any Python sequence. ``load`` should be picklable (a bound method or a
    ``functools.partial``) so the sequence can cross into data-loader worker processes.

    Example:
        >>> frames = LazyFrames(3, lambda i: i * 10)
        >>> len(frames), frames[-1], frames[0:2]
        (3, 20, [0, 10])
    """

    def __init__(self, length: int, load: Callable[[int], Frame]) -> None:
        self._length, self._load = int(length), load

    def __len__(self) -> int:
        return self._length

    @overload
    def __getitem__(self, index: int) -> Frame: ...

    @overload
    def __getitem__(self, index: slice) -> list[Frame]: ...

    def __getitem__(self, index):
        if isinstance(index, slice):
            return [self[i] for i in range(*index.indices(len(self)))]
        if not hasattr(index, "__index__"):
            raise TypeError(f"frame index must be an integer, got {type(index).__name__}")
        i = index.__index__()
        if i < 0:
            i += len(self)
        if not 0 <= i < len(self):
            raise IndexError(f"frame index {index} out of range for {len(self)} frames")
        return self._load(i)
