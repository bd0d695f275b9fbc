"""services.wire: weights cross Ray's object store as numpy arrays and come back as equal tensors
without a copy (issue 6, weight push; the bandwidth itself is bench/bench_weight_push.py's)."""
from __future__ import annotations

import numpy as np
import pytest
import ray
import torch

from services.wire import WireWeights, from_wire, to_wire


def state_dict() -> dict[str, torch.Tensor]:
    gen = torch.Generator().manual_seed(0)
    return {
        "embed.weight": torch.randn(7, 5, generator=gen),
        "norm.weight": torch.randn(5, generator=gen).to(torch.bfloat16),  # numpy has no bf16
        "head.weight": torch.randn(5, 7, generator=gen).t(),  # not contiguous
        "rope.inv_freq": torch.arange(3, dtype=torch.float64),
        "step": torch.tensor(4, dtype=torch.int64),  # 0-dim
    }


def assert_same(a: dict, b: dict) -> None:
    assert list(a) == list(b)
    for name in a:
        assert a[name].dtype == b[name].dtype and a[name].shape == b[name].shape, name
        assert torch.equal(a[name], b[name]), name


def test_round_trip_keeps_names_dtypes_shapes_and_values():
    sd = state_dict()
    wire = to_wire(sd)
    assert all(isinstance(b, np.ndarray) and b.dtype == np.uint8 and b.ndim == 1 for b in wire.buffers)
    assert len(wire.buffers) == len(sd)  # tensors of their own storages: one buffer each
    assert wire.tensors["norm.weight"][2:] == ("bfloat16", (5,))
    assert wire.nbytes == sum(t.nbytes for t in sd.values())
    assert_same(from_wire(wire), sd)


def test_views_of_one_storage_travel_as_one_buffer_and_tied_ones_once():
    """A flat learner's parameters (learner.flat) cross as one buffer per dtype: Ray's put pays per
    buffer (services/wire.py). Tied weights are the same bytes, sent once."""
    from learner.flat import flatten_parameters_

    model = torch.nn.Sequential(torch.nn.Embedding(11, 6), torch.nn.Linear(6, 11), torch.nn.LayerNorm(11))
    model[1].weight = model[0].weight  # tied, as a toy policy's head may be
    model[2].to(torch.bfloat16)
    flats = flatten_parameters_(model)
    sd = model.state_dict()
    wire = to_wire(sd)
    assert len(wire.buffers) == 2 == len(flats)  # float32 and bfloat16
    distinct = sum(t.nbytes for name, t in sd.items() if name != "1.weight")
    assert distinct <= wire.nbytes <= sum(f.nbytes for f in flats)  # the tied one once, and padding only
    assert wire.tensors["0.weight"][:2] == wire.tensors["1.weight"][:2]
    assert all(offset % 64 == 0 for _, offset, _, _ in wire.tensors.values())
    back = from_wire(wire)
    assert_same(back, sd)
    assert back["0.weight"].data_ptr() == back["1.weight"].data_ptr()


def test_slices_of_a_larger_storage_travel_alone():
    """Views far apart in one storage (a slice of a big tensor) are not packed with what lies between."""
    big = torch.arange(10_000, dtype=torch.float32)
    sd = {"head": big[:10], "tail": big[-10:]}
    wire = to_wire(sd)
    assert len(wire.buffers) == 2 and wire.nbytes == 80
    assert_same(from_wire(wire), sd)


@pytest.mark.parametrize("name", ["float8_e4m3fn", "float8_e5m2", "float8_e4m3fnuz", "float8_e5m2fnuz",
                                  "float8_e8m0fnu", "float4_e2m1fn_x2"])
def test_every_one_byte_torch_dtype_numpy_lacks_round_trips_bit_for_bit(name):
    """A review found float8_e8m0fnu and float4_e2m1fn_x2 missing: `to_wire` raised on them."""
    if not hasattr(torch, name):
        pytest.skip(f"this torch has no {name}")
    raw = torch.randint(0, 256, (4, 6), dtype=torch.uint8, generator=torch.Generator().manual_seed(1))
    tensor = raw.view(getattr(torch, name))
    back = from_wire(to_wire({"w": tensor}))["w"]
    assert back.dtype == tensor.dtype and back.shape == tensor.shape
    assert torch.equal(back.view(torch.uint8), raw)


def test_no_copy_on_either_side_for_contiguous_cpu_tensors():
    sd = state_dict()
    wire = to_wire(sd)
    assert wire.buffers[wire.tensors["embed.weight"][0]].ctypes.data == sd["embed.weight"].data_ptr()
    back = from_wire(wire)
    assert back["embed.weight"].data_ptr() == sd["embed.weight"].data_ptr()
    assert back["norm.weight"].data_ptr() == sd["norm.weight"].data_ptr()


def test_a_plain_state_dict_passes_through():
    sd = state_dict()
    assert_same(from_wire(sd), sd)


def test_bad_wire_dtype_is_an_error_not_garbage():
    wire = to_wire({"w": torch.ones(2, dtype=torch.bfloat16)})
    for bad in ("no_such_dtype", "nn"):
        wire.tensors["w"] = (0, 0, bad, (2,))
        with pytest.raises(ValueError, match=bad):
            from_wire(wire)


def test_through_the_object_store_an_actor_gets_equal_tensors_and_loads_them(local_ray):
    @ray.remote(num_cpus=0)
    class Receiver:
        def load(self, weights: WireWeights) -> dict:
            model = torch.nn.Linear(5, 7)
            tensors = from_wire(weights)
            model.load_state_dict({"weight": tensors["embed.weight"], "bias": torch.zeros(7)})  # copies
            index, offset, _, _ = weights.tensors["embed.weight"]
            array = weights.buffers[index]
            shared = tensors["embed.weight"].data_ptr() == array.ctypes.data + offset  # from_wire made no copy
            return {"values": {k: v.clone() for k, v in tensors.items()}, "shared": shared,
                    "writable": array.flags.writeable,
                    "loaded": model.weight.detach().clone()}

    sd = state_dict()
    receiver = Receiver.remote()
    got = ray.get(receiver.load.remote(ray.put(to_wire(sd))))
    assert_same(got["values"], {k: v.contiguous() for k, v in sd.items()})
    assert got["writable"] is False  # zero-copy: Ray handed the actor the object store's bytes
    assert got["shared"] is True
    assert torch.equal(got["loaded"], sd["embed.weight"])
    ray.kill(receiver)


def test_an_empty_tensor_keeps_its_dtype_and_shape_and_a_plain_state_dict_passes_through():
    """Each tensor travels with its torch dtype and shape, one of no elements too (no bytes to view);
    `from_wire` of a state dict that is not on the wire hands back its own tensors, no copy."""
    back = from_wire(to_wire({"e": torch.empty(0, 3, dtype=torch.bfloat16), "x": torch.ones(2)}))
    assert (back["e"].dtype, tuple(back["e"].shape)) == (torch.bfloat16, (0, 3))
    assert torch.equal(back["x"], torch.ones(2))
    plain = state_dict()
    assert all(from_wire(plain)[name] is plain[name] for name in plain)
