"""Tile binning without a host sync, for loops that render many frames of one scene (training).

The exact binning (``raster_bin``) reads M, the number of (tile, splat) pairs, on the host to size
its lists: the host waits there for the device once per render, so it can never queue the next
iteration's work while the device finishes this one. ``BinCapacity`` sizes the lists by a capacity
it keeps from the M values of earlier renders instead (native op ``raster_bin_capacity``: the lists
are exact whenever M ≤ capacity) and reads each M later, once the device has passed it:

- ``capacity`` = ``headroom`` × the largest M of the last ``window`` renders it has read, at least
  ``min_capacity``. It grows as soon as a larger M is read and shrinks when that target falls below
  capacity / headroom².
- A render whose key (cameras, splats, image size, device) differs from the previous one's, or the
  first one, uses the exact binning (one sync): densification changes the splat count, so in
  training this costs one sync per densification step.
- An overflow (M > capacity) truncates the lists: the render of that frame is missing splats. The
  caller learns it on the device as ``complete`` (a 0-d bool tensor, False on overflow) and, one or
  more renders later, on the host as ``overflows`` (a count), when the capacity has already grown to
  cover that M. Training multiplies the loss by ``complete``, so a truncated frame contributes no
  gradient (Adam's moments still decay that step).

CPU tensors have no queue to protect: M is read at once there, and the lists are the same as on
CUDA for the same capacity.
"""

from __future__ import annotations

import math
from collections import deque

import torch
from torch import Tensor

from .._native import native_op
from ._op import _check_bin_inputs, bin_tiles

__all__ = ["BinCapacity", "bin_tiles_capacity"]


def bin_tiles_capacity(
    rect: Tensor, depth: Tensor, width: int, height: int, capacity: int
) -> tuple[Tensor, Tensor, Tensor]:
    """``bin_tiles`` with lists sized by ``capacity`` instead of M (no host sync).

    Returns tile_start [C·TY·TX + 1] int32, ids [capacity] int32 and m [1] int64 (M, on the inputs'
    device). When M ≤ capacity, tile_start and ids[:M] equal ``bin_tiles``' lists and ids[M:] is -1.
    When M > capacity the lists hold the first ``capacity`` pairs in slot order (splats in index
    order, each splat's tiles row-major), sorted like the exact lists; tile_start[-1] = capacity.
    """
    _check_bin_inputs(rect, depth, width, height)
    if not isinstance(capacity, int) or isinstance(capacity, bool) or not 0 <= capacity < 2**31:
        raise ValueError(f"capacity: expected an int in [0, 2^31 - 1], got {capacity!r}")
    return native_op("raster_bin_capacity", depth.device)(rect, depth, width, height, capacity)


class BinCapacity:
    """Keeps the list capacity of repeated renders; pass it as ``rasterize(..., binning=...)``.

    headroom: capacity / largest recent M (> 1). window: how many read M values the capacity
    covers. min_capacity: smallest capacity. max_pending: renders whose M may stay unread; the
    oldest is waited for beyond that (bounds how far the host runs ahead, and the pinned buffers).
    Counters: ``exact`` renders binned exactly (with a sync), ``capacity_renders``, ``overflows``
    (renders found truncated), ``max_m`` the largest M read.
    """

    def __init__(
        self, headroom: float = 1.3, window: int = 256, min_capacity: int = 4096, max_pending: int = 8
    ):
        if not (isinstance(headroom, (int, float)) and math.isfinite(headroom) and headroom > 1.0):
            raise ValueError(f"headroom: expected a finite number > 1, got {headroom!r}")
        for name, v in (("window", window), ("min_capacity", min_capacity), ("max_pending", max_pending)):
            if not isinstance(v, int) or isinstance(v, bool) or v < 1:
                raise ValueError(f"{name}: expected a positive int, got {v!r}")
        self.headroom = float(headroom)
        self.min_capacity = min_capacity
        self.max_pending = max_pending
        self.capacity: int | None = None
        self._key: tuple | None = None
        self._recent: deque[int] = deque(maxlen=window)
        self._pending: deque[tuple] = deque()  # (event, pinned m, capacity used)
        self._free: list[Tensor] = []  # pinned one-element buffers to reuse
        self.exact = 0
        self.capacity_renders = 0
        self.overflows = 0
        self.max_m = 0

    def stats(self) -> dict[str, int | None]:
        """Counters and the current capacity (reads pending M values that are ready; no wait)."""
        self._drain()
        return {
            "capacity": self.capacity,
            "exact": self.exact,
            "capacity_renders": self.capacity_renders,
            "overflows": self.overflows,
            "max_m": self.max_m,
            "pending": len(self._pending),
        }

    def flush(self) -> None:
        """Wait for every pending M and account for it (e.g. before logging ``overflows``)."""
        self._drain(keep=0)

    def bin(
        self, rect: Tensor, depth: Tensor, width: int, height: int
    ) -> tuple[Tensor, Tensor, Tensor | None]:
        """(tile_start, ids, complete): ``complete`` is None for an exact binning, else a 0-d bool
        tensor on the device, False when the lists were truncated."""
        key = (tuple(depth.shape), width, height, depth.device)
        self._drain()
        if self.capacity is None or key != self._key:
            tile_start, ids = bin_tiles(rect, depth, width, height)
            self._key = key
            self.exact += 1
            self._observe(int(ids.numel()), None)  # M is the list length: known on the host
            return tile_start, ids, None
        cap = self.capacity
        tile_start, ids, m = bin_tiles_capacity(rect, depth, width, height, cap)
        self.capacity_renders += 1
        complete = (m <= cap).reshape(())
        if m.device.type == "cpu":
            self._observe(int(m[0]), cap)
        else:
            buf = self._free.pop() if self._free else torch.empty(1, dtype=torch.int64, pin_memory=True)
            buf.copy_(m, non_blocking=True)
            ev = torch.cuda.Event()
            ev.record()
            self._pending.append((ev, buf, cap))
            self._drain(keep=self.max_pending)
        return tile_start, ids, complete

    def _drain(self, keep: int | None = None) -> None:
        """Account for every pending M whose copy has landed; with ``keep``, wait for the oldest
        ones until at most ``keep`` stay pending."""
        while self._pending:
            ev, buf, cap = self._pending[0]
            if keep is not None and len(self._pending) > keep:
                ev.synchronize()
            elif not ev.query():
                break
            self._pending.popleft()
            m = int(buf[0])
            self._free.append(buf)
            self._observe(m, cap)

    def _observe(self, m: int, cap: int | None) -> None:
        if cap is not None and m > cap:
            self.overflows += 1
        self.max_m = max(self.max_m, m)
        self._recent.append(m)
        if m >= 2**31:
            raise RuntimeError(
                f"raster binning: {m} (tile, splat) pairs exceed the int32 list range (2^31 - 1): render "
                "fewer cameras per call, a smaller image or fewer / smaller splats"
            )
        target = min(2**31 - 1, max(self.min_capacity, math.ceil(self.headroom * max(self._recent))))
        if self.capacity is None or target > self.capacity or target * self.headroom**2 < self.capacity:
            self.capacity = target
