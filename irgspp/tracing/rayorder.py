"""Ray reordering for coherent traversal: rays that start close together and point into the same
octant are traced side by side.

On a GPU the 32 rays of a warp advance together: a warp costs what its slowest ray costs, and its
rays' loads hit the same cache lines only when they visit the same BVH nodes. Stage 2's secondary
rays are laid out pixel by pixel (a pixel's samples go every way from one point) over random
pixels, so a warp mixes directions. ``coherent_order`` sorts rays by (direction octant, Morton code
of the origin); rays that are not traced (an empty t range) go last, so that whole warps of them
end at once. Tracing in that order and scattering the results back changes no ray's result, only
which rays share a warp (the tracer's per-ray work does not depend on its neighbours).
"""

from __future__ import annotations

import torch
from torch import Tensor

__all__ = ["coherent_order", "morton3"]

_BITS = 10  # per axis: a 30-bit Morton code


def _spread3(v: Tensor) -> Tensor:
    """int64 values < 2^10 -> their bits spread to every third position (bit i -> bit 3i).
    Elementwise: all three axes of an [N,3] tensor in one pass (13 ops, not 3 x 13)."""
    v = v & 0x3FF
    v = (v | (v << 16)) & 0x030000FF
    v = (v | (v << 8)) & 0x0300F00F
    v = (v | (v << 4)) & 0x030C30C3
    v = (v | (v << 2)) & 0x09249249
    return v


def _interleave(bits: Tensor) -> Tensor:
    """[N,3] int64 with disjoint bit patterns -> x | y << 1 | z << 2 (as a sum: the bits do not
    overlap), [N]."""
    shifts = torch.arange(3, device=bits.device, dtype=torch.int64)
    return (bits << shifts).sum(1)


def morton3(points: Tensor, lo: Tensor | None = None, hi: Tensor | None = None) -> Tensor:
    """30-bit Morton codes (int64 [N]) of points [N,3] quantised to 2^10 cells per axis of the box
    [lo, hi] (default: the points' own bounds; a flat axis maps to cell 0). Non-finite coordinates
    map to cell 0."""
    if points.dim() != 2 or points.shape[1] != 3:
        raise ValueError(f"points: expected [N,3], got {list(points.shape)}")
    p = torch.nan_to_num(points.detach().to(torch.float32), nan=0.0, posinf=0.0, neginf=0.0)
    if p.shape[0] == 0:
        return torch.zeros(0, dtype=torch.int64, device=points.device)
    lo = p.amin(0) if lo is None else lo.to(p)
    hi = p.amax(0) if hi is None else hi.to(p)
    ext = (hi - lo).clamp(min=torch.finfo(torch.float32).tiny)
    cells = ((p - lo) / ext * (1 << _BITS)).clamp(0, (1 << _BITS) - 1).to(torch.int64)
    return _interleave(_spread3(cells))


def coherent_order(origins: Tensor, dirs: Tensor, active: Tensor | None = None) -> Tensor:
    """A permutation (int64 [R]) of rays o + t·d: by direction octant (the signs of d, 3 bits), then
    by the Morton code of the origin within the origins' bounds; rays with ``active`` False last.

    origins, dirs: [R,3]; active: optional [R] bool (e.g. t_max > t_min). Trace
    ``origins[order], dirs[order]`` and put result row j back at ``order[j]``
    (``out[order] = res``). Stable for equal keys; on the rays' device, no host synchronisation.
    """
    if origins.shape != dirs.shape or origins.dim() != 2 or origins.shape[1] != 3:
        raise ValueError(
            f"origins, dirs: expected equal [R,3] shapes, got {list(origins.shape)}, {list(dirs.shape)}"
        )
    d = dirs.detach()
    octant = _interleave((d < 0).to(torch.int64))
    key = (octant << (3 * _BITS)) | morton3(origins)
    if active is not None:
        if active.shape != (origins.shape[0],):
            raise ValueError(f"active: expected [{origins.shape[0]}], got {list(active.shape)}")
        key = torch.where(active.to(torch.bool), key, torch.full_like(key, 1 << (3 * _BITS + 3)))
    return torch.sort(key, stable=True).indices
