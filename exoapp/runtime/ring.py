"""Single-producer, single-consumer ring buffer of tick rows.

The control thread pushes one row per tick (one memcpy); the recorder drains whole blocks. Indices are
plain Python ints written by one side only, so with the GIL no lock is needed: the producer writes the
row, *then* advances ``head``; the consumer reads up to ``head``, *then* advances ``tail``.
"""

from __future__ import annotations

from typing import Protocol

import numpy as np
from numpy.typing import NDArray


class Ring(Protocol):
    """What the control loop needs of a ring buffer (in-process or shared memory)."""

    dropped: int

    def free(self) -> int: ...
    def push(self, row: NDArray[np.float64]) -> bool: ...
    def drain(self, max_rows: int | None = None) -> NDArray[np.float64]: ...


class RingBuffer:
    def __init__(self, capacity: int, width: int) -> None:
        self.capacity = int(capacity)
        self.data: NDArray[np.float64] = np.zeros((self.capacity, width))
        self.head = 0  # rows ever pushed (producer)
        self.tail = 0  # rows ever drained (consumer)
        self.dropped = 0  # rows lost because the consumer fell behind

    def free(self) -> int:
        return self.capacity - (self.head - self.tail)

    def push(self, row: NDArray[np.float64]) -> bool:
        """Append a row; returns False (and counts a drop) if the buffer is full."""
        if self.head - self.tail >= self.capacity:
            self.dropped += 1
            return False
        self.data[self.head % self.capacity] = row
        self.head += 1
        return True

    def drain(self, max_rows: int | None = None) -> NDArray[np.float64]:
        """Copy out the rows pushed since the last drain (oldest first)."""
        head = self.head
        n = head - self.tail
        if max_rows is not None:
            n = min(n, max_rows)
        if n <= 0:
            return self.data[:0].copy()
        i0 = self.tail % self.capacity
        i1 = i0 + n
        if i1 <= self.capacity:
            out = self.data[i0:i1].copy()
        else:
            out = np.concatenate((self.data[i0:], self.data[: i1 - self.capacity]))
        self.tail += n
        return out
