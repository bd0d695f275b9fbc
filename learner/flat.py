"""Flat parameter storage: every parameter of a module as a view into one buffer per dtype.

The learner keeps its policy's parameters this way so that its weights leave it in few large
buffers instead of one per tensor (issue 6, weight push): Ray's put copies each out-of-band buffer
of over 1 MiB with a pool of threads started for that buffer, a fixed cost per buffer that, for a
503 MB state dict of 60 tensors on a 2-core host, made the put about 1.3x as long as one buffer of
the same bytes (`bench/bench_weight_push.py`; twice as long with the other core busy).
`services.wire.to_wire` sends each buffer once (`shared_spans`), so the push of a flat learner's
state dict is one buffer per dtype.

    flats = flatten_parameters_(model)     # before the optimiser is made; values unchanged

Each parameter keeps its object (optimisers and `state_dict` see the same `Parameter`s), its shape
and its contiguous strides; only its storage moves, and every one starts at a multiple of
`ALIGN_BYTES` (64) into its buffer on the CPU, as every tensor of torch's CPU allocator does, and
of 512 on a GPU, as the CUDA caching allocator's do, so kernels see the alignment they saw before
and compute the same bits (tests/learner/test_flat.py, on the CPU). The padding between parameters
is zeros. A parameter whose `.data` is later replaced (`module.to(...)`,
`load_state_dict(assign=True)`) simply leaves its buffer: `shared_spans` then finds it alone.
"""
from __future__ import annotations

from typing import Iterable, Mapping

import torch

ALIGN_BYTES = 64  # torch's CPU allocator alignment (c10 gAlignment)
DEVICE_ALIGN_BYTES = 512  # the CUDA caching allocator's block size: a GPU tensor starts at a multiple of it


def align_bytes_on(device: torch.device) -> int:
    """Where a fresh tensor on `device` starts, as a multiple of bytes: each parameter starts so."""
    return ALIGN_BYTES if device.type == "cpu" else DEVICE_ALIGN_BYTES


def flatten_parameters_(module: torch.nn.Module) -> list[torch.Tensor]:
    """Move `module`'s parameters (tied ones once) into one zero-padded buffer per (device, dtype),
    each at an offset aligned as a fresh tensor there would be (`align_bytes_on`), in
    `module.parameters()` order; the buffers."""
    groups: dict[tuple[torch.device, torch.dtype], list[torch.nn.Parameter]] = {}
    for param in module.parameters():
        groups.setdefault((param.device, param.dtype), []).append(param)
    flats = []
    for (device, dtype), params in groups.items():
        step = max(1, align_bytes_on(device) // dtype.itemsize)
        offsets, total = [], 0
        for param in params:
            offsets.append(total)
            total += -(-param.numel() // step) * step
        flat = torch.zeros(total, dtype=dtype, device=device)
        with torch.no_grad():
            for param, offset in zip(params, offsets):
                view = flat[offset:offset + param.numel()].view(param.shape)
                view.copy_(param)
                param.data = view
        flats.append(flat)
    return flats


def shared_spans(tensors: Mapping[str, torch.Tensor], slack_bytes: int = DEVICE_ALIGN_BYTES
                 ) -> list[tuple[torch.Tensor, dict[str, int]]]:
    """Group contiguous tensors by the storage they view: per group, one uint8 tensor over the span
    of storage bytes they cover (from a multiple of `ALIGN_BYTES`) and each name's byte offset into
    it. Tensors of one storage form one group when the span holds nothing else but gaps of under
    `slack_bytes` per tensor (alignment padding, as `flatten_parameters_` leaves); otherwise, and
    for a tensor alone, each is its own. Tensors viewing the same bytes (tied weights) share them.
    No byte is copied."""
    by_storage: dict[tuple, list[tuple[str, torch.Tensor, int, int]]] = {}
    for name, tensor in tensors.items():
        if not tensor.is_contiguous():
            raise ValueError(f"{name} is not contiguous")
        start = tensor.storage_offset() * tensor.element_size()
        key = (tensor.device, tensor.untyped_storage().data_ptr())
        by_storage.setdefault(key, []).append((name, tensor, start, start + tensor.nbytes))
    groups = []
    for members in by_storage.values():
        lo, hi = min(m[2] for m in members), max(m[3] for m in members)
        lo -= lo % ALIGN_BYTES  # offsets keep the storage's alignment, whatever dtypes view it
        if hi - lo <= _covered(members) + slack_bytes * len(members):
            groups.append((_bytes(members[0][1], lo, hi), {name: start - lo for name, _, start, _ in members}))
        else:
            groups += [(_bytes(t, start, end), {name: 0}) for name, t, start, end in members]
    return groups


def _covered(members: Iterable[tuple[str, torch.Tensor, int, int]]) -> int:
    """Bytes in the union of the members' [start, end) ranges."""
    covered, reach = 0, None
    for _, _, start, end in sorted(members, key=lambda m: m[2]):
        if reach is None or start >= reach:
            covered, reach = covered + end - start, end
        elif end > reach:
            covered, reach = covered + end - reach, end
    return covered


def _bytes(tensor: torch.Tensor, start: int, end: int) -> torch.Tensor:
    """Storage bytes [start, end) of `tensor`'s storage as a uint8 tensor (a view, no copy)."""
    return torch.empty(0, dtype=torch.uint8, device=tensor.device).set_(
        tensor.untyped_storage(), start, (end - start,), (1,))
