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
    assert all(isinstance(a, np.ndarray) for a in wire.arrays.values())
    assert wire.dtypes == {"norm.weight": "bfloat16"}
    assert wire.arrays["norm.weight"].dtype == np.int16
    assert wire.nbytes == sum(t.nbytes for t in sd.values())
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
    assert np.shares_memory(wire.arrays["embed.weight"], sd["embed.weight"].numpy())
    back = from_wire(wire)
    assert back["embed.weight"].data_ptr() == sd["embed.weight"].data_ptr()
    assert back["norm.weight"].data_ptr() == sd["norm.weight"].data_ptr()


def test_a_plain_state_dict_passes_through():
    sd = state_dict()
    assert_same(from_wire(sd), sd)


def test_bad_wire_dtype_is_an_error_not_garbage():
    wire = to_wire({"w": torch.ones(2, dtype=torch.bfloat16)})
    wire.dtypes["w"] = "no_such_dtype"
    with pytest.raises(AttributeError):
        from_wire(wire)


def test_through_the_object_store_an_actor_gets_equal_tensors_and_loads_them(local_ray):
    @ray.remote(num_cpus=0)
    class Receiver:
        def load(self, weights: WireWeights) -> dict:
            model = torch.nn.Linear(5, 7)
            tensors = from_wire(weights)
            model.load_state_dict({"weight": tensors["embed.weight"], "bias": torch.zeros(7)})  # copies
            array = weights.arrays["embed.weight"]
            shared = tensors["embed.weight"].data_ptr() == array.ctypes.data  # from_wire made no copy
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
