"""Where the learner lives (`optim.device`) and what it hands out: CPU tensors whatever its device.

The CPU tests check the rules and the copies; the CUDA tests (marked `gpu`, skipped where torch sees
no GPU) check that a learner on a GPU, in one process or sharded over NCCL ranks, computes what the
CPU learner computes and hands out CPU tensors only, so a driver without a GPU can hold its state
and policy.
"""
import copy
import io
import os

import pytest
import torch
import torch.multiprocessing as mp
from pydantic import ValidationError

from learner.learner import Learner, LearnerSettings, module_copy
from qsgrpo.config import JobConfig
from qsgrpo.local import build_learner, learner_device
from qsgrpo.run import refuse_changed_resume
from tests.learner.test_learner import PAD, groups_of, make_learner, run_iteration, same, tiny_llama, weights

cuda = pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA GPU")


def tensors_of(model: torch.nn.Module) -> list[torch.Tensor]:
    """Parameters, buffers and tensor attributes: everything `module_copy` has to place."""
    return [*model.parameters(), *model.buffers(),
            *(v for m in model.modules() for v in vars(m).values() if isinstance(v, torch.Tensor))]


def every_tensor(value):
    if isinstance(value, torch.Tensor):
        yield value
    elif isinstance(value, dict):
        for v in value.values():
            yield from every_tensor(v)
    elif isinstance(value, (list, tuple)):
        for v in value:
            yield from every_tensor(v)


def job(**sections) -> JobConfig:
    return JobConfig.model_validate(sections)


# --- which device --------------------------------------------------------------------------------

@pytest.mark.parametrize("sections, gpu, expected", [
    ({}, False, "cpu"),
    ({}, True, "cuda"),                                                           # local: the process's GPU
    ({"ray": {"backend": "ray"}}, True, "cpu"),                                   # declares none: takes none
    ({"ray": {"backend": "ray", "learner_gpus": 1}}, True, "cuda"),
    ({"ray": {"backend": "ray", "learner_gpus": 0.5}}, True, "cuda"),
    ({"ray": {"backend": "ray", "learner_gpus": 1}}, False, "cpu"),               # declared, none seen
    ({"optim": {"device": "cpu"}}, True, "cpu"),
    ({"optim": {"device": "cuda"}}, True, "cuda"),
])
def test_auto_takes_a_gpu_the_learner_may_use(monkeypatch, sections, gpu, expected):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: gpu)  # the rule, not a GPU, is under test
    assert learner_device(job(**sections)) == torch.device(expected)


def test_cuda_without_a_gpu_is_refused_before_the_policy_loads(monkeypatch, tmp_path):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    with pytest.raises(ValueError, match="optim.device is 'cuda' but the learner's process sees no CUDA GPU"):
        build_learner(job(optim={"device": "cuda"}), str(tmp_path / "no-policy-here"))


def test_a_ray_cuda_learner_must_declare_its_gpu():
    with pytest.raises(ValidationError, match=r"optim.device = 'cuda' in a Ray job needs ray.learner_gpus > 0") as err:
        job(optim={"device": "cuda"}, ray={"backend": "ray"})
    assert [e["loc"] for e in err.value.errors()] == [("ray",)]
    assert job(optim={"device": "cuda"}, ray={"backend": "ray", "learner_gpus": 1}).optim.device == "cuda"
    assert job(optim={"device": "cuda"}).optim.device == "cuda"  # a local job: checked where it starts


def test_a_resume_may_move_the_learner(tmp_path):
    """A checkpoint holds CPU tensors, so the same run resumes on another device."""
    saved = tmp_path / "config.json"
    saved.write_text(job(optim={"device": "cpu"}).model_dump_json())
    refuse_changed_resume(job(optim={"device": "cuda"}), saved)
    with pytest.raises(ValueError, match="optim.lr"):
        refuse_changed_resume(job(optim={"device": "cuda", "lr": 1e-3}), saved)


def test_policy_and_reference_must_share_a_device():
    policy = tiny_llama(0, tied=True)
    with pytest.raises(ValueError, match="the reference is on meta, the policy on cpu"):
        Learner(policy, module_copy(policy, "meta"), PAD, LearnerSettings())


def test_a_resume_restores_the_generators_of_the_gpus_it_sees(monkeypatch):
    """A state saved where 2 GPUs were visible resumes where 1 is (a Ray learner with learner_gpus = 1):
    the seen GPU's generator is restored, and a CPU-saved state (no GPU generators) restores none."""
    saved = make_learner().state()
    restored = []
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "device_count", lambda: 1)
    monkeypatch.setattr(torch.cuda, "set_rng_state", lambda state, index: restored.append((state, index)))
    two = torch.arange(4, dtype=torch.uint8), torch.arange(4, 8, dtype=torch.uint8)
    make_learner().load_state({**saved, "rng": {**saved["rng"], "cuda": list(two)}})
    assert len(restored) == 1 and restored[0][1] == 0 and torch.equal(restored[0][0], two[0])
    restored.clear()
    make_learner().load_state({**saved, "rng": {**saved["rng"], "cuda": []}})
    assert restored == []


# --- what leaves the learner ---------------------------------------------------------------------

def test_module_copy_places_every_tensor_on_the_target_device():
    """The meta device needs no memory: every tensor of the copy must be there, so none was copied on
    the original's device on the way (a plain deepcopy would, then `.to` moves it)."""
    model = tiny_llama(0, tied=True)
    model.model.rotary_emb.cached = torch.ones(3)  # a tensor attribute that is neither parameter nor buffer
    model.model.embed_tokens.weight.requires_grad_(False)
    copied = module_copy(model, "meta")
    assert all(t.device.type == "meta" for t in tensors_of(copied))
    assert copied.lm_head.weight is copied.model.embed_tokens.weight  # still tied
    assert copied.model.rotary_emb.cached.device.type == "meta"
    assert not copied.model.embed_tokens.weight.requires_grad
    assert all(p.requires_grad for n, p in copied.named_parameters() if "embed_tokens" not in n)
    assert all(t.device.type == "cpu" for t in tensors_of(model))  # the original stays where it was


def test_module_copy_to_the_cpu_is_an_equal_independent_model():
    model = tiny_llama(0, tied=True)
    copied = module_copy(model, "cpu")
    assert same(weights(copied), weights(model))
    assert not {t.untyped_storage().data_ptr() for t in tensors_of(copied)} & {
        t.untyped_storage().data_ptr() for t in tensors_of(model)}
    ids = torch.tensor([[5, 6, 7, 8]])
    with torch.no_grad():
        assert torch.equal(copied(ids).logits, model(ids).logits)
        copied.model.embed_tokens.weight.add_(1.0)
    assert torch.equal(copied.lm_head.weight, copied.model.embed_tokens.weight)
    assert not torch.equal(copied.lm_head.weight, model.lm_head.weight)


def test_a_cpu_learner_hands_out_a_copy_of_its_policy_and_a_state_later_steps_do_not_change():
    """`cpu_policy` copies on the CPU too (since the learner's parameters are flat: a pickled view
    carries its whole buffer), so neither it nor `state()` shares a storage with the live learner."""
    learner = make_learner(lr=5e-3)
    handed = learner.cpu_policy()
    assert handed is not learner.policy and same(weights(handed), weights(learner.policy))
    assert not {t.untyped_storage().data_ptr() for t in tensors_of(handed)} & {
        t.untyped_storage().data_ptr() for t in tensors_of(learner.policy)}
    run_iteration(learner, groups_of(0))
    state = learner.state()
    buf = io.BytesIO()
    torch.save(state, buf)
    live = {t.untyped_storage().data_ptr() for t in [*learner.policy.parameters(), *every_tensor(
        learner.optimizer.state_dict())]}
    assert not {t.untyped_storage().data_ptr() for t in every_tensor(state)} & live
    run_iteration(learner, groups_of(1))
    buf.seek(0)
    saved = torch.load(buf, weights_only=True)
    assert same(state["model"], saved["model"])
    assert all(torch.equal(a, b) for a, b in zip(every_tensor(state["optimizer"]), every_tensor(saved["optimizer"])))


# --- on a GPU ------------------------------------------------------------------------------------

def _cuda_pair(**settings) -> tuple[Learner, Learner]:
    cpu = make_learner(seed=0, **settings)
    policy = copy.deepcopy(cpu.policy).cuda()
    return cpu, Learner(policy, copy.deepcopy(policy), PAD, cpu.settings)


@pytest.mark.gpu
@cuda
def test_a_cuda_learner_computes_what_the_cpu_learner_does():
    cpu, gpu = _cuda_pair(lr=5e-3, updates_per_iteration=2)
    assert gpu.device.type == "cuda"
    for version in range(2):
        groups = groups_of(version)
        ref_cpu, ref_gpu = cpu.ref_logprobs(groups), gpu.ref_logprobs(groups)
        for a, b in zip(ref_cpu, ref_gpu):
            torch.testing.assert_close(b.cpu(), a, atol=1e-4, rtol=1e-4)
        m_cpu, m_gpu = cpu.update(groups, None, ref_cpu), gpu.update(groups, None, ref_gpu)
        assert m_gpu["steps_taken"] == m_cpu["steps_taken"] == 2
        assert m_gpu["loss"] == pytest.approx(m_cpu["loss"], abs=1e-4)
    # AdamW steps each weight by about lr * sign(gradient): where a gradient is within float noise of
    # 0 the two devices may step it opposite ways, so a few weights may differ by up to 2 lr a step.
    diffs = torch.cat([(weights(gpu.policy)[k].cpu() - v).abs().flatten() for k, v in weights(cpu.policy).items()])
    assert float((diffs > 1e-4).float().mean()) < 1e-3
    assert float(diffs.max()) <= 2 * 5e-3 * 4 + 1e-6  # 4 steps


@pytest.mark.gpu
@cuda
def test_a_cuda_learners_log_probs_exist_when_they_are_returned(monkeypatch):
    """The loop times the reference pass by when `ref_logprobs` returns: a GPU learner waits for its
    kernels there, so that time is not counted in the update that reads them next."""
    _, gpu = _cuda_pair(lr=5e-3)
    waited, real = [], torch.cuda.synchronize
    monkeypatch.setattr(torch.cuda, "synchronize", lambda device=None: (waited.append(device), real(device)))
    gpu.ref_logprobs(groups_of(0))
    assert waited == [gpu.device]
    assert torch.cuda.current_stream(gpu.device).query()  # nothing queued is left to run


@pytest.mark.gpu
@cuda
def test_a_cuda_learner_hands_out_cpu_tensors_and_resumes_from_them():
    _, gpu = _cuda_pair(lr=5e-3)
    run_iteration(gpu, groups_of(0))
    state = gpu.state()
    assert all(t.device.type == "cpu" for t in every_tensor(state))
    assert all(t.device.type == "cpu" for t in gpu.export_weights().values())
    policy = gpu.cpu_policy()
    assert all(t.device.type == "cpu" for t in tensors_of(policy))
    assert same(weights(policy), {k: v.cpu() for k, v in weights(gpu.policy).items()})
    buf = io.BytesIO()
    torch.save(state, buf)
    buf.seek(0)

    _, resumed = _cuda_pair(lr=5e-3)
    resumed.load_state(torch.load(buf, weights_only=True))
    assert all(s["exp_avg"].device.type == "cuda" for s in resumed.optimizer.state.values())
    ma, mb = run_iteration(gpu, groups_of(1)), run_iteration(resumed, groups_of(1))
    assert ma.keys() == mb.keys() and all(mb[k] == pytest.approx(ma[k], rel=1e-6, abs=1e-7) for k in ma)
    for name, value in weights(gpu.policy).items():
        torch.testing.assert_close(weights(resumed.policy)[name], value, atol=1e-6, rtol=1e-6)


def sharded_rank(rank: int, world: int, port: int, model_dir: str, out: str, backend: str = "nccl") -> None:
    """One rank of a `ShardedLearner` group on GPU `rank` (NCCL): one iteration in float32 and one in
    bfloat16, from the checkpoint dir as a job's learner loads it; rank 0 saves what it gathered.
    (`backend` gloo runs the same on CPU ranks: how the test was tried where no GPU was lent.)"""
    from learner.sharded import ShardedLearner, host_group
    from tests.learner import sharded_ranks

    device = torch.device("cuda", rank) if backend == "nccl" else torch.device("cpu")
    if device.type == "cuda":
        torch.cuda.set_device(device)
    with host_group(rank, world, port, backend, timeout_s=120):
        for dtype in ("float32", "bfloat16"):
            settings = LearnerSettings(**{**sharded_ranks.SETTINGS, "compute_dtype": dtype})
            learner = ShardedLearner.from_pretrained(model_dir, PAD, settings, device=device)
            shard_devices = {p.to_local().device.type for p in learner.policy.parameters()}
            metrics = sharded_ranks.iterate(learner, sharded_ranks.three_groups())
            weights, state, policy = learner.export_weights(), learner.state(), learner.cpu_policy()
            if rank == 0:
                torch.save({"metrics": metrics, "weights": weights, "state": state, "policy": policy,
                            "shard_devices": shard_devices}, os.path.join(out, f"{dtype}.pt"))


@pytest.mark.gpu
@cuda
def test_a_sharded_learner_on_nccl_ranks_computes_what_the_cpu_learner_does(tmp_path):
    """`ShardedLearner` over every visible GPU (up to 2; one GPU is a group of one): shards on the
    GPUs, what it hands out on the CPU, and the step the one-process CPU learner takes, in float32
    (within GPU rounding) and in bfloat16 (the same direction)."""
    from learner.model import load_policy
    from services.local import free_port
    from tests.learner import sharded_ranks

    world = min(torch.cuda.device_count(), 2)
    tiny_llama(3, tied=True).save_pretrained(tmp_path / "sft")
    mp.spawn(sharded_rank, args=(world, free_port(), str(tmp_path / "sft"), str(tmp_path)), nprocs=world)
    policy = load_policy(tmp_path / "sft")
    start = weights(policy)
    cpu = Learner(policy, copy.deepcopy(policy), PAD, LearnerSettings(**sharded_ranks.SETTINGS))
    expected = sharded_ranks.iterate(cpu, sharded_ranks.three_groups())
    exact = cpu.export_weights()
    for dtype in ("float32", "bfloat16"):
        got = torch.load(tmp_path / f"{dtype}.pt", weights_only=False)
        assert got["shard_devices"] == {"cuda"}, dtype
        assert all(t.device.type == "cpu" for t in [*every_tensor(got["state"]), *got["weights"].values(),
                                                     *tensors_of(got["policy"])]), dtype
        assert got["metrics"]["steps_taken"] == 1 and got["metrics"]["first_step_ratio_dev"] == 0.0, dtype
        tolerance = 1e-4 if dtype == "float32" else 5e-3
        assert got["metrics"]["grad_norm"] == pytest.approx(expected["grad_norm"], rel=tolerance), dtype
        moved = torch.cat([(got["weights"][k] - start[k]).flatten() for k in start])
        wanted = torch.cat([(exact[k] - start[k]).flatten() for k in start])
        assert float(torch.nn.functional.cosine_similarity(moved, wanted, dim=0)) > 0.9, dtype
        if dtype == "float32":  # as test_a_cuda_learner_computes_what_the_cpu_learner_does: AdamW's sign flips
            diffs = (moved - wanted).abs()
            assert float((diffs > 1e-4).float().mean()) < 1e-3 and float(diffs.max()) <= 2 * 3e-3 + 1e-6
        assert same(weights(got["policy"]), got["weights"]), dtype


@pytest.mark.gpu
@cuda
def test_a_cuda_learners_parameters_are_flat_at_the_allocators_alignment_and_cross_as_one_buffer():
    """learner.flat on a GPU: every parameter a view of one buffer at a multiple of 512 bytes (as the
    CUDA caching allocator places a fresh tensor), and the wire format copies that one span to the
    host, equal to the parameters."""
    from learner.flat import DEVICE_ALIGN_BYTES
    from learner.model import state_dict_for_engine
    from services.wire import from_wire, to_wire

    _, gpu = _cuda_pair(lr=5e-3)
    run_iteration(gpu, groups_of(0))
    params = list(gpu.policy.parameters())
    base = min(p.data_ptr() for p in params)
    assert len({p.untyped_storage().data_ptr() for p in params}) == 1
    assert all((p.data_ptr() - base) % DEVICE_ALIGN_BYTES == 0 for p in params)
    wire = to_wire(state_dict_for_engine(gpu.policy))
    assert len(wire.buffers) == 1
    assert same(from_wire(wire), {k: v.cpu() for k, v in state_dict_for_engine(gpu.policy).items()})
