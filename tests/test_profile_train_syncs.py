"""scripts/profile_train.py's host-sync classification: a value read of a CPU tensor waits for no
GPU in a GPU run (the camera draw of a CPU generator), but counts in a CPU run, where the tool
cannot tell which tensors would live on the GPU."""

from __future__ import annotations

import os
import sys

import torch

sys.path.insert(0, os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "scripts"))

import profile_train  # noqa: E402


def test_cpu_scalar_read_is_not_a_gpu_sync():
    f = torch.ops.aten._local_scalar_dense.default
    t = torch.zeros(())
    assert profile_train._is_sync(f, (t,), {}, "", on_gpu=False)
    assert not profile_train._is_sync(f, (t,), {}, "", on_gpu=True)
    # other ops are unaffected
    add = torch.ops.aten.add.Tensor
    assert not profile_train._is_sync(add, (t, t), {}, "", on_gpu=True)
    copy = torch.ops.aten._to_copy.default
    assert profile_train._is_sync(copy, (t,), {"device": torch.device("meta")}, "", on_gpu=True)
