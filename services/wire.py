"""Weights on the wire between the learner and the rollout actors (issue 6, weight push).

Ray pickles torch tensors in-band: a `ray.put` of a torch state dict copies every byte twice and
each receiving actor deserialises its own private replica. numpy arrays instead travel out-of-band
and reach every actor on the node as zero-copy, read-only views of the shared object store
(`bench/bench_weight_push.py` measures both). So the Ray backend sends `WireWeights`: each tensor's
bytes as a numpy array, plus the torch dtype where numpy has no equal one (bfloat16, the float8
types and packed float4 travel as same-width integer views). The engine's weight load copies the
tensors into its own parameters, which is the only copy a receiver makes.

    wire = to_wire(state_dict)        # learner side: no copy for CPU tensors (detach + numpy view)
    state_dict = from_wire(wire)      # actor side: torch views of the arrays, no copy

The tensors `from_wire` returns share memory with the arrays, which may be read-only object-store
memory: read them (copy them into parameters), never write them in place.
"""
from __future__ import annotations

import warnings
from dataclasses import dataclass, field
from typing import Mapping

import numpy as np
import torch

# torch dtypes without a numpy equivalent -> the integer type of the same width they travel as
_VIEWED = {torch.bfloat16: torch.int16}
for _name in ("float8_e4m3fn", "float8_e5m2", "float8_e4m3fnuz", "float8_e5m2fnuz", "float8_e8m0fnu",
              "float4_e2m1fn_x2"):  # every one-byte torch dtype numpy lacks (fp4 x2: two values per byte)
    if hasattr(torch, _name):
        _VIEWED[getattr(torch, _name)] = torch.uint8


@dataclass
class WireWeights:
    """A state dict as numpy arrays; `dtypes[name]` is set (e.g. "bfloat16") for viewed tensors."""

    arrays: dict[str, np.ndarray]
    dtypes: dict[str, str] = field(default_factory=dict)

    @property
    def nbytes(self) -> int:
        return int(sum(a.nbytes for a in self.arrays.values()))


def to_wire(state_dict: Mapping[str, torch.Tensor]) -> WireWeights:
    """Numpy views of the tensors (moved to CPU and made contiguous first where they are not)."""
    arrays, dtypes = {}, {}
    for name, tensor in state_dict.items():
        t = tensor.detach().cpu().contiguous()
        if t.dtype in _VIEWED:
            dtypes[name] = str(t.dtype).removeprefix("torch.")
            t = t.view(_VIEWED[t.dtype])
        arrays[name] = t.numpy()
    return WireWeights(arrays, dtypes)


def from_wire(wire: WireWeights | Mapping[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """Torch tensors viewing the arrays (no copy). A plain state dict passes through unchanged."""
    if not isinstance(wire, WireWeights):
        return dict(wire)
    out = {}
    with warnings.catch_warnings():
        # object-store arrays are read-only; the engine only reads them (module docstring)
        warnings.filterwarnings("ignore", message="The given NumPy array is not writable")
        for name, array in wire.arrays.items():
            t = torch.from_numpy(array)
            if name in wire.dtypes:
                t = t.view(getattr(torch, wire.dtypes[name]))
            out[name] = t
    return out
