"""Weights on the wire between the learner and the rollout actors (issue 6, weight push).

Ray pickles torch tensors in-band: a `ray.put` of a torch state dict copies every byte twice and
each receiving actor deserialises its own private replica. numpy arrays instead travel out-of-band
and reach every actor on the node as zero-copy, read-only views of the shared object store
(`bench/bench_weight_push.py` measures both). So the Ray backend sends `WireWeights`: the bytes of
the storages the tensors view, as uint8 numpy arrays, and each tensor's buffer, byte offset, torch
dtype and shape (so bfloat16, the float8 types and packed float4, which numpy lacks, travel like any
other). Tensors viewing one storage travel in one buffer: the learner keeps its parameters in one
buffer per dtype (`learner.flat`), because Ray's put pays a fixed cost per buffer of over 1 MiB
(a pool of copy threads started for each) that made the put of a 503 MB state dict of 60
tensors about 1.3x as long as one buffer of the same bytes on a 2-core host (twice as long with
the other core busy). The engine's weight load copies the tensors into its own parameters, which
is the only copy a receiver makes.

    wire = to_wire(state_dict)        # learner side: no copy for CPU tensors (byte views of their storages)
    state_dict = from_wire(wire)      # actor side: torch views of the buffers, no copy

The tensors `from_wire` returns share memory with the arrays, which may be read-only object-store
memory: read them (copy them into parameters), never write them in place.
"""
from __future__ import annotations

import math
import warnings
from dataclasses import dataclass, field
from typing import Mapping

import numpy as np
import torch

from learner.flat import shared_spans


@dataclass
class WireWeights:
    """A state dict as numpy byte buffers and where each tensor lies in them.

    `buffers`: 1-D uint8 arrays; `tensors[name]` = (buffer index, byte offset, torch dtype name,
    shape). Tensors that view one storage share its buffer (`learner.flat.shared_spans`): a flat
    learner's parameters travel as one buffer per dtype, tied weights once."""

    buffers: list[np.ndarray]
    tensors: dict[str, tuple[int, int, str, tuple[int, ...]]] = field(default_factory=dict)

    @property
    def nbytes(self) -> int:
        return int(sum(b.nbytes for b in self.buffers))


def to_wire(state_dict: Mapping[str, torch.Tensor]) -> WireWeights:
    """Byte views of the tensors' storages, one buffer per storage they share (made contiguous first
    where they are not, and moved to the CPU one buffer at a time, so a GPU learner's flat
    parameters cross to the host in one copy per dtype)."""
    tensors = {name: t.detach().contiguous() for name, t in state_dict.items()}
    buffers, table = [], {}
    for span, offsets in shared_spans(tensors):
        index = len(buffers)
        buffers.append(span.cpu().numpy())
        for name, offset in offsets.items():
            t = tensors[name]
            table[name] = (index, offset, str(t.dtype).removeprefix("torch."), tuple(t.shape))
    return WireWeights(buffers, {name: table[name] for name in state_dict})


def from_wire(wire: WireWeights | Mapping[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """Torch tensors viewing the buffers (no copy). A plain state dict passes through unchanged."""
    if not isinstance(wire, WireWeights):
        return dict(wire)
    with warnings.catch_warnings():
        # object-store arrays are read-only; the engine only reads them (module docstring)
        warnings.filterwarnings("ignore", message="The given NumPy array is not writable")
        buffers = [torch.from_numpy(b) for b in wire.buffers]
    out = {}
    for name, (index, offset, dtype_name, shape) in wire.tensors.items():
        dtype = getattr(torch, dtype_name, None)
        if not isinstance(dtype, torch.dtype):
            raise ValueError(f"{name}: {dtype_name!r} is not a torch dtype")
        count = math.prod(shape)
        if count == 0:  # no bytes to view (and a view of none cannot change its dtype)
            out[name] = torch.empty(shape, dtype=dtype)
            continue
        size = count * dtype.itemsize
        out[name] = buffers[index][offset:offset + size].view(dtype).view(shape)
    return out
