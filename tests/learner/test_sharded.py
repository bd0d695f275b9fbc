"""The FSDP learner (learner.sharded) on two gloo ranks against the one-process Learner.

One spawned 2-rank group runs every scenario (tests/learner/sharded_ranks.py); each test reads
its results and compares them with a Learner run here on the same model and groups. Equal up to
float rounding: the two sum the same gradients in another order.
"""
import copy
import math

import pytest
import torch
import torch.multiprocessing as mp

from learner.learner import Learner, LearnerSettings
from learner.model import load_policy
from learner.sharded import share_bounds
from services.local import free_port
from tests.learner import sharded_ranks
from tests.learner.test_learner import PAD, groups_of, tiny_llama
from tests.learner.tiny_vlm import tiny_qwen2_vl

WORLD = 2
COMPARED = ("loss", "grad_norm", "kl_mean", "clip_frac", "ratio_mean", "ratio_max", "ratio_min",
            "surrogate_mean", "lr", "tokens", "groups", "responses", "version", "step", "steps_taken")


def one_process(seed=0, tied=False) -> Learner:
    policy = tiny_llama(seed, tied)
    return Learner(policy, copy.deepcopy(policy), PAD, LearnerSettings(**sharded_ranks.SETTINGS))


def one_process_vlm(**settings) -> Learner:
    from tests.learner.tiny_vlm import processor

    policy = tiny_qwen2_vl()
    return Learner(policy, copy.deepcopy(policy), PAD, LearnerSettings(**{**sharded_ranks.SETTINGS, **settings}),
                   processor=processor())


@pytest.fixture(scope="module")
def ranks(tmp_path_factory):
    out = tmp_path_factory.mktemp("sharded")
    resumed = one_process(seed=2, tied=True)  # the one-process run the group resumes (scenario "resumed")
    sharded_ranks.iterate(resumed, sharded_ranks.three_groups())
    torch.save(resumed.state(), out / "one_process_state.pt")
    sharded_ranks.write_vlm_frames(str(out))
    sft = tiny_llama(3, tied=True)
    sft.generation_config.eos_token_id, sft.generation_config.temperature = [2, 7], 0.7
    sft.generation_config.do_sample = True
    sharded_ranks.write_checkpoint(sft, str(out), "sft")
    sharded_ranks.write_checkpoint(tiny_llama(3, tied=True).to(torch.bfloat16), str(out), "sft_bf16")
    sharded_ranks.write_checkpoint(tiny_qwen2_vl(), str(out), "vlm_sft")
    torch.save(one_process().state(), out / "empty_state.pt")  # before any step: no AdamW state
    frameless = one_process_vlm(weight_decay=0.1)  # after a batch without frames: no AdamW state for the tower
    sharded_ranks.iterate(frameless, sharded_ranks.frameless_groups())
    torch.save(frameless.state(), out / "vlm_frameless_state.pt")
    mp.spawn(sharded_ranks.run, args=(WORLD, free_port(), str(out)), nprocs=WORLD)
    load = lambda name, rank: torch.load(out / f"{name}-rank{rank}.pt", weights_only=False)
    return load, resumed, str(out)


def assert_metrics_match(sharded: dict, single: dict):
    for key in COMPARED:
        assert sharded[key] == pytest.approx(single[key], rel=1e-5, abs=1e-6), key


def assert_weights_match(a: dict, b: dict, atol: float = 1e-5):
    """Within 1e-5: seen up to 1.3e-6 apart after two AdamW steps at lr 3e-3 (the size of one step,
    which a wrong gradient would move a weight by)."""
    assert a.keys() == b.keys()
    for name in a:
        assert torch.allclose(a[name], b[name], atol=atol), name


@pytest.mark.parametrize("n, expected", [(3, [(0, 2), (2, 3)]), (1, [(0, 1), (1, 1)]), (4, [(0, 2), (2, 4)])])
def test_shares_are_contiguous_and_as_equal_as_possible(n, expected):
    assert [share_bounds(n, WORLD, r) for r in range(WORLD)] == expected


def test_two_ranks_train_as_one_process(ranks):
    """Uneven shares (2 + 1 groups): the same metrics every iteration and the same weights after two."""
    load, *_ = ranks
    single = one_process()
    expected = [sharded_ranks.iterate(single, sharded_ranks.three_groups()) for _ in range(2)]
    for rank in range(WORLD):
        got = load("train", rank)
        for a, b in zip(got["metrics"], expected):
            assert_metrics_match(a, b)
        assert got["ref_shapes"] == [(len(g.responses), max(map(len, g.responses)))
                                     for g in sharded_ranks.three_groups()[slice(*share_bounds(3, WORLD, rank))]]
    assert_weights_match(load("train", 0)["weights"], single.export_weights())
    assert load("train", 1)["weights"] == {} and load("train", 1)["policy"] is None


def test_rank_zero_state_has_the_one_process_format(ranks):
    """Optimiser state keyed by parameter index, as Learner.state() writes it; scheduler and counters equal."""
    load, *_ = ranks
    single = one_process()
    for _ in range(2):
        sharded_ranks.iterate(single, sharded_ranks.three_groups())
    got, want = load("train", 0)["state"], single.state()
    assert (got["step"], got["version"], got["steps_skipped"]) == (want["step"], want["version"], 0)
    assert got["scheduler"] == want["scheduler"]
    assert_weights_match(got["model"], want["model"])
    assert got["optimizer"]["param_groups"] == want["optimizer"]["param_groups"]
    assert got["optimizer"]["state"].keys() == want["optimizer"]["state"].keys()
    for index, values in want["optimizer"]["state"].items():
        for key, value in values.items():
            assert torch.allclose(got["optimizer"]["state"][index][key], value, atol=1e-6), (index, key)
    assert load("train", 1)["state"]["model"] == {}


def test_cpu_policy_is_the_whole_trained_model_and_runs(ranks):
    """Plain tensors, the trained weights, and buffers (RoPE's inv_freq, not in a state dict) that
    compute: its log-probs are the one-process learner's policy's."""
    load, *_ = ranks
    got = load("train", 0)
    policy = got["policy"]
    assert not any(hasattr(p, "full_tensor") or p.is_meta for p in [*policy.parameters(), *policy.buffers()])
    assert_weights_match({k: v for k, v in policy.state_dict().items()}, got["weights"])
    single = one_process()
    for _ in range(2):
        sharded_ranks.iterate(single, sharded_ranks.three_groups())
    assert torch.allclose(got["policy_logprobs"], sharded_ranks.response_logprobs(single.policy), atol=1e-5)


def test_a_rank_without_groups_still_trains_with_the_others(ranks):
    """One group over two ranks: rank 1 only runs padding passes, and the step is the group's."""
    load, *_ = ranks
    single = one_process()
    expected = sharded_ranks.iterate(single, groups_of()[:1])
    for rank in range(WORLD):
        assert_metrics_match(load("one_group", rank)["metrics"], expected)
    assert_weights_match(load("one_group", 0)["weights"], single.export_weights())


def test_a_non_finite_input_on_one_rank_skips_the_step_on_every_rank(ranks):
    load, *_ = ranks
    for rank in range(WORLD):
        got = load("nan", rank)
        assert got["metrics"]["steps_skipped"] == 1 and got["metrics"]["skipped_nonfinite_inputs"] == 1
        assert got["step"] == 0 and "loss" not in got["metrics"]
    assert_weights_match(load("nan", 0)["after"], load("nan", 0)["before"])
    for rank in range(WORLD):  # in a rank's first group, not its last: the reason stays "inputs"
        got = load("nan_first_group", rank)["metrics"]
        assert got["steps_skipped"] == 1 and got["skipped_nonfinite_inputs"] == 1


def test_two_updates_per_iteration_capture_old_logprobs_once_as_one_process_does(ranks):
    """The Learner's contract, on which the sharded one builds: with old=None a group's old log-probs
    are captured at its first forward pass, so the second step's ratio moves off 1."""
    load, *_ = ranks
    policy = tiny_llama(0)
    single = Learner(policy, copy.deepcopy(policy), PAD,
                     LearnerSettings(**{**sharded_ranks.SETTINGS, "updates_per_iteration": 2}))
    expected = sharded_ranks.iterate(single, sharded_ranks.three_groups())
    assert expected["ratio_max"] > 1.0
    for rank in range(WORLD):
        assert_metrics_match(load("two_updates", rank)["metrics"], expected)
    assert_weights_match(load("two_updates", 0)["weights"], single.export_weights())


def test_a_one_process_checkpoint_resumes_on_two_ranks(ranks):
    """Tied embeddings; the group starts from the SFT weights, one step behind the state it loads."""
    load, resumed, _ = ranks
    expected = sharded_ranks.iterate(resumed, sharded_ranks.three_groups())
    for rank in range(WORLD):
        got = load("resumed", rank)
        assert (got["version"], got["step"]) == (2, 2)
        assert_metrics_match(got["metrics"], expected)
    assert_weights_match(load("resumed", 0)["weights"], resumed.export_weights())
    assert not math.isnan(expected["loss"])


def test_from_pretrained_reads_the_weights_on_rank_zero_only(ranks):
    """Rank 1 is given a dir that holds only config.json: both models are built on the meta device
    and every rank's shards, and buffers in no state dict (RoPE's inv_freq), come from rank 0. The
    step is that of a one-process learner loaded from the dir; tied embeddings stay tied and the
    checkpoint policy keeps the dir's generation config."""
    load, _, out = ranks
    policy = load_policy(f"{out}/sft")
    single = Learner(policy, copy.deepcopy(policy), PAD, LearnerSettings(**sharded_ranks.SETTINGS))
    expected = sharded_ranks.iterate(single, sharded_ranks.three_groups())
    for rank in range(WORLD):
        got = load("pretrained", rank)
        assert_metrics_match(got["metrics"], expected)
        assert got["tied"]
    got = load("pretrained", 0)
    assert_weights_match(got["weights"], single.export_weights())
    assert (got["generation"]["eos_token_id"], got["generation"]["temperature"]) == ([2, 7], 0.7)
    assert "source" in load("no_source", 0)


def test_the_stored_dtype_is_a_half_precision_only_where_every_floating_tensor_is_stored_so(tmp_path):
    from safetensors.torch import save_file

    from learner.sharded import stored_dtype

    def saved(name, model):
        model.save_pretrained(tmp_path / name)
        return str(tmp_path / name)

    assert stored_dtype(saved("bf16", tiny_llama(0).to(torch.bfloat16))) == torch.bfloat16
    assert stored_dtype(saved("fp16", tiny_llama(0).to(torch.float16))) == torch.float16
    assert stored_dtype(saved("fp32", tiny_llama(0))) == torch.float32
    mixed = tiny_llama(0).to(torch.bfloat16)
    mixed.lm_head.float()  # one float32 tensor: a bfloat16 read would round it
    assert stored_dtype(saved("mixed", mixed)) == torch.float32
    sharded = tmp_path / "sharded"  # several files and their index
    tiny_llama(0).to(torch.bfloat16).save_pretrained(sharded, max_shard_size="20KB")
    assert len(list(sharded.glob("model-*.safetensors"))) > 1 and not (sharded / "model.safetensors").exists()
    assert stored_dtype(str(sharded)) == torch.bfloat16
    (tmp_path / "bin").mkdir()  # weights as pytorch_model.bin: float32, whatever other file is there
    torch.save(tiny_llama(0).state_dict(), tmp_path / "bin" / "pytorch_model.bin")
    save_file({"x": torch.zeros(2, dtype=torch.bfloat16)}, tmp_path / "bin" / "extra.safetensors")
    assert stored_dtype(str(tmp_path / "bin")) == torch.float32


def test_a_bfloat16_checkpoint_is_read_in_bfloat16_and_trains_as_its_float32_load(ranks):
    """Rank 0 holds a checkpoint stored in bfloat16 as one bfloat16 copy (`stored_dtype`), half a
    float32 one; the shards are float32 and receive it upcast, which is exact, so the step, the
    weights and RoPE's buffers are those of the one-process learner loaded in float32 from the dir."""
    load, _, out = ranks
    policy = load_policy(f"{out}/sft_bf16")
    single = Learner(policy, copy.deepcopy(policy), PAD, LearnerSettings(**sharded_ranks.SETTINGS))
    expected = sharded_ranks.iterate(single, sharded_ranks.three_groups())
    assert load("stored_bf16", 0)["read"] == {torch.bfloat16} and load("stored_bf16", 1)["read"] == set()
    for rank in range(WORLD):
        got = load("stored_bf16", rank)
        assert got["param_dtypes"] == {torch.float32}
        assert_metrics_match(got["metrics"], expected)
    got = load("stored_bf16", 0)
    assert_weights_match(got["weights"], single.export_weights())
    buffers = dict(load_policy(f"{out}/sft_bf16").named_buffers())
    assert got["buffers"].keys() == buffers.keys() and all(torch.equal(got["buffers"][k], v) for k, v in buffers.items())


def test_bfloat16_passes_over_float32_shards(ranks):
    """compute_dtype bfloat16: FSDP gathers bfloat16 copies for the passes (every Linear computes in
    bfloat16) while the shards, AdamW's moments and the gathered weights stay float32; the step is
    the float32 one up to bfloat16 rounding (measured: gradient norm 4e-4 apart, relative)."""
    load, *_ = ranks
    single = one_process()
    start = {k: v.clone() for k, v in single.export_weights().items()}
    expected = sharded_ranks.iterate(single, sharded_ranks.three_groups())
    for rank in range(WORLD):
        got = load("bf16", rank)
        assert got["seen"] == {torch.bfloat16}
        assert got["param_dtypes"] == got["moment_dtypes"] == {torch.float32}
        assert got["metrics"]["steps_taken"] == 1 and got["metrics"]["first_step_ratio_dev"] == 0.0
        assert got["metrics"]["grad_norm"] == pytest.approx(expected["grad_norm"], rel=5e-3)
        assert got["metrics"]["grad_norm"] != expected["grad_norm"]  # rounded otherwise: bfloat16 was used
    weights, exact = load("bf16", 0)["weights"], single.export_weights()
    assert {w.dtype for w in weights.values()} == {torch.float32}
    moved = torch.cat([(weights[k] - start[k]).flatten() for k in start])
    wanted = torch.cat([(exact[k] - start[k]).flatten() for k in start])
    assert float(torch.nn.functional.cosine_similarity(moved, wanted, dim=0)) > 0.9


def test_a_vlm_trains_on_two_ranks_as_in_one_process(ranks):
    """A tiny Qwen2-VL from a checkpoint dir (`from_pretrained`: rank 1 reads only its config),
    groups with and without frames (rank 1's share has none, its padding pass has some): its
    decoder layers are FSDP units, the vision tower is in the root, which every pass gathers and
    gives a gradient (zero where unused), so the collectives match; the step is the one-process
    VLM learner's. With the vision blocks as units, gloo aborted on a size mismatch."""
    load, _, out = ranks
    single = one_process_vlm()
    expected = sharded_ranks.iterate(single, sharded_ranks.vlm_groups(out))
    for rank in range(WORLD):
        assert_metrics_match(load("vlm", rank)["metrics"], expected)
    assert_weights_match(load("vlm", 0)["weights"], single.export_weights())


def test_a_state_taken_before_the_first_step_changes_nothing(ranks):
    """torch's full optimiser-state getter and setter fill an empty AdamW state by a step at lr 0
    (step 1, zero moments): the next real step would then take Adam's step-2 bias correction. Both
    ways here (state() of a fresh group; load_state of a fresh one-process state) the next step is
    the one-process learner's first."""
    load, *_ = ranks
    single = one_process()
    expected = sharded_ranks.iterate(single, sharded_ranks.three_groups())
    for rank in range(WORLD):
        got = load("fresh", rank)
        assert_metrics_match(got["metrics"], expected)
        assert_metrics_match(got["loaded_metrics"], expected)
    got = load("fresh", 0)
    assert got["state"]["optimizer"]["state"] == {} and got["state"]["step"] == 0
    assert_weights_match(got["weights"], single.export_weights())
    assert_weights_match(got["loaded_weights"], single.export_weights())


def test_the_cpu_policy_keeps_the_sft_generation_config(ranks):
    """What vLLM reads from a checkpoint's generation_config.json (eos ids, sampling defaults)."""
    load, *_ = ranks
    config = load("generation", 0)
    assert config["eos_token_id"] == [2, 7] and config["temperature"] == 0.7 and config["do_sample"] is True
    assert load("generation", 1) is None


def test_a_vlm_batch_without_frames_leaves_the_vision_tower_as_one_process_does(ranks):
    """No group has frames: one process gives the vision tower no gradient, so AdamW neither steps
    nor decays it and keeps no state for it; the group does the same (its zero-weighted touches of
    the tower are dropped). A one-process state without the tower's AdamW state then resumes on the
    group and trains on frames as the one-process learner does."""
    load, _, out = ranks
    single = one_process_vlm(weight_decay=0.1)
    expected = sharded_ranks.iterate(single, sharded_ranks.frameless_groups())
    states = len(single.optimizer.state)
    assert 0 < states < len(list(single.policy.parameters()))  # the tower has none
    saved = sorted(single.state()["optimizer"]["state"])
    continued = sharded_ranks.iterate(single, sharded_ranks.vlm_groups(out))
    for rank in range(WORLD):
        got = load("vlm_frameless", rank)
        assert_metrics_match(got["metrics"], expected)
        assert got["states"] == got["resumed_states"] == states
        assert_metrics_match(got["resumed_metrics"], continued)
    assert load("vlm_frameless", 0)["saved_states"] == saved  # state() of a partial AdamW state: the same entries
    # the tower's first AdamW step (lr * g / (|g| + eps)) magnifies the rounding of its smallest
    # gradients: seen 2.3e-5 apart; a wrong AdamW state (step 2's bias correction) moves it 7.7e-4
    assert_weights_match(load("vlm_frameless", 0)["resumed_weights"], single.export_weights(), atol=1e-4)
    first = one_process_vlm(weight_decay=0.1)
    sharded_ranks.iterate(first, sharded_ranks.frameless_groups())
    assert_weights_match(load("vlm_frameless", 0)["weights"], first.export_weights())
