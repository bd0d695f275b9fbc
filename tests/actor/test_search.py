"""search_many (SPEC 3) driven by a scripted engine to exact visit counts, choices and stats."""
import math

import pytest

from actor.search import SearchConfig, SearchTask, search_many
from scripted_engine import CLOSE, NEWLINE, ScriptedEngine, decode, reward_by_meta, s, terminal, unit

P, Q, R = (100, 101), (200, 201, 202), (300,)
A, B, C, D = unit(11, 12), unit(13), unit(14), unit(15)
REWARDS = {50: 1.0, 51: 0.4, 52: 0.9, 53: 0.0, 54: 0.2, 55: 0.1, 56: 0.1, 57: 0.3, 58: 0.5}


def scenario(prompt=P):
    """Root: A twice (one going on to C), B, one terminal-only; then B's and A's children."""
    return {
        prompt: [s(A, terminal(50)), s(A, C, terminal(51)), s(B, terminal(52), lp=-0.2), s(terminal(53))],
        prompt + tuple(B): [s(C, terminal(54)), s(terminal(55)), s(terminal(56)), s(D, terminal(57))],
        prompt + tuple(A): [s(terminal(58))] * 4,
    }


def config(**kw):
    base = dict(close_step_id=CLOSE, k=3, b=4, d=5, g=8, hq_threshold=5.0, max_tokens=64)
    return SearchConfig(**{**base, **kw})


def task(prompt=P, rewards=REWARDS, sample_id="x"):
    return SearchTask(sample_id, prompt, reward_by_meta(rewards))


def puct(q, p, parent_n, n):
    return q + 1.5 * p * math.sqrt(max(parent_n, 1)) / (1 + n)


def test_full_search_visits_q_choices_and_stats_by_hand():
    engine = ScriptedEngine(scenario(), version=7)
    (res,) = search_many(engine, [task()], config())
    # simulation 1 (root): A gets r=1.0 and 0.4, B gets 0.9, the terminal-only response no edge
    pa = math.exp(-0.5) / (math.exp(-0.5) + math.exp(-0.2))  # geometric priors: A -0.5, B -0.2
    assert puct(0.9, 1 - pa, 3, 1) > puct(0.7, pa, 3, 2)  # -> simulation 2 expands B
    # after simulation 2: B: N=5, W=0.9+0.2+0.1+0.1+0.3=1.6
    assert puct(0.7, pa, 7, 2) > puct(1.6 / 5, 1 - pa, 7, 5)  # -> simulation 3 expands A
    assert [[r.prefix_ids for r in call] for call in engine.sample_calls] == [[P], [P + tuple(B)], [P + tuple(A)]]
    assert [[r.max_tokens for r in call] for call in engine.sample_calls] == [[64], [61], [60]]
    assert all(r.n == 4 for call in engine.sample_calls for r in call)

    ea, eb = res.tree.root.edges
    assert (ea.n, eb.n) == (6, 5)
    assert ea.w == pytest.approx(1.0 + 0.4 + 4 * 0.5) and eb.w == pytest.approx(1.6)
    assert ea.q == pytest.approx(3.4 / 6) and eb.q == pytest.approx(0.32)
    ec, ed = eb.child.edges
    assert (ec.unit.token_ids, ec.n, ec.w) == (tuple(C), 1, 0.2)
    assert (ed.unit.token_ids, ed.n, ed.w) == (tuple(D), 1, 0.3)
    assert ea.child.edges == [] and res.tree.is_exhausted(ea.child)

    st = res.stats
    assert (st.simulations, st.nodes, st.best_reward) == (3, 5, 1.0)
    assert not st.early_stopped and not st.exhausted
    assert st.generated_tokens == (11 + 14 + 10 + 7) + (10 + 7 + 7 + 10) + 4 * 7
    assert st.prefix_tokens == 4 * 2 + 4 * 5 + 4 * 6
    assert st.cached_prefix_tokens == 4 * 5 + 4 * 6  # both child prefixes were seen in simulation 1


def test_omega_root_apart_from_omega_mcts_and_full_responses():
    engine = ScriptedEngine(scenario(), version=7)
    scored: list[str] = []  # every text the search handed to r (SPEC 3: each full response is scored)
    rule = reward_by_meta(REWARDS)
    (res,) = search_many(engine, [SearchTask("x", P, lambda text: scored.append(text) or rule(text))], config())
    assert scored == [r.text for r in res.omega_mcts]  # the whole response, units included, not the suffix
    assert len(res.omega_mcts) == 12 and res.omega_root == res.omega_mcts[:4]
    assert [r.reward for r in res.omega_root] == [1.0, 0.4, 0.9, 0.0]
    assert [r.depth for r in res.omega_mcts] == [0] * 4 + [1] * 8
    assert res.best is res.omega_mcts[0] and all(r.version == 7 for r in res.omega_mcts)
    deep = res.omega_mcts[4]  # B's child, first suffix: B (from the root completion, lp -0.2) + C + T
    assert deep.token_ids == tuple(B + C + terminal(54))
    assert deep.text == decode(B) + decode(C + terminal(54))
    assert deep.logprobs == (-0.2,) * 3 + (-0.5,) * 10
    assert deep.confidence == pytest.approx((3 * -0.2 + 10 * -0.5) / 13)
    assert deep.reward == 0.2


@pytest.mark.parametrize("g, hq, sims, stopped", [
    (3, 0.9, 1, True),   # 4 responses > 3 and max r = 1.0 >= 0.9 after simulation 1
    (4, 0.9, 2, True),   # |Omega| = 4 is not > 4: one more simulation
    (3, 1.1, 3, False),  # never reaches delta_hq: the whole budget K = 3
    (3, 1.0, 1, True),   # max r equal to delta_hq is enough (SPEC 3: max r >= delta_hq)
])
def test_early_stop(g, hq, sims, stopped):
    engine = ScriptedEngine(scenario())
    (res,) = search_many(engine, [task()], config(g=g, hq_threshold=hq))
    assert res.stats.simulations == sims == len(engine.sample_calls)
    assert res.stats.early_stopped is stopped and len(res.omega_mcts) == 4 * sims


def test_every_request_samples_at_the_jobs_temperature_and_top_p():
    engine = ScriptedEngine(scenario())
    search_many(engine, [task()], config(temperature=0.7, top_p=0.9))
    requests = [r for call in engine.sample_calls for r in call]
    assert len(requests) == 3 and {(r.temperature, r.top_p) for r in requests} == {(0.7, 0.9)}


def test_depth_limit_ends_search_by_exhaustion():
    engine = ScriptedEngine(scenario())
    (res,) = search_many(engine, [task()], config(k=6, d=1))
    assert len(engine.sample_calls) == 3  # root, B, A; then nothing new under depth 1
    assert res.tree.root.edges[1].child.edges == []  # B's suffixes held units C and D: no edges at D
    assert res.stats.exhausted and res.stats.simulations == 3 and res.stats.nodes == 3
    assert not res.stats.early_stopped


def test_a_policy_that_writes_a_newline_between_units_is_searched_below_depth_one():
    """Every suffix below the root then starts with the newline after its parent's </think_step>;
    its first unit is still an edge, so the search goes on down (before, depth 1 had no children
    and the tree was exhausted after two simulations), and a deep response is the exact text."""
    nl = [NEWLINE]
    a_c = P + tuple(A + nl + C)
    engine = ScriptedEngine({P: [s(A, nl, B, nl, terminal(50), lp=-0.1)] * 4,
                             P + tuple(A): [s(nl, C, nl, terminal(51), lp=-0.3)] * 4,
                             a_c: [s(nl, terminal(52), lp=-0.7)] * 4})
    (res,) = search_many(engine, [task()], config(k=3))
    assert [[r.prefix_ids for r in call] for call in engine.sample_calls] == [[P], [P + tuple(A)], [a_c]]
    deep = res.omega_mcts[-1]
    assert deep.depth == 2 and deep.token_ids == tuple(A + nl + C + nl + terminal(52))
    # each token's log-prob from the call that sampled it: both units' (depth 1 and 2), then the suffix's
    assert deep.logprobs == (-0.1,) * len(A) + (-0.3,) * len(nl + C) + (-0.7,) * len(nl + terminal(52))
    assert deep.text == decode(A + nl + C + nl + terminal(52)) and deep.reward == REWARDS[52]
    assert [e.unit.text for e in res.tree.root.edges[0].child.edges] == ["\n" + decode(C)]


def test_root_with_only_terminal_suffixes_ends_after_one_simulation():
    engine = ScriptedEngine({P: [s(terminal(50)), s(terminal(52)), s(terminal(50)), s(terminal(53))]})
    (res,) = search_many(engine, [task()], config(k=6))
    assert len(engine.sample_calls) == 1 and res.stats.exhausted and res.stats.nodes == 1
    assert len(res.omega_root) == 4 and res.best.reward == 1.0 and res.best is res.omega_root[0]


def test_many_samples_share_one_engine_call_per_round():
    script = scenario(P)
    script[Q] = [s(terminal(50))] * 4  # exhausted after one simulation
    script[R] = [s(A, terminal(60)), s(B, terminal(50)), s(A, terminal(50)), s(terminal(50))]
    engine = ScriptedEngine(script)
    tasks = [task(P, {**REWARDS, 50: 0.8}, "x"), task(Q, REWARDS, "y"), task(R, {60: 2.0}, "z")]
    res = search_many(engine, tasks, config(g=3, hq_threshold=1.5))
    assert [[r.prefix_ids for r in call] for call in engine.sample_calls] == [
        [P, Q, R], [P + tuple(B)], [P + tuple(A)]]
    x, y, z = res
    assert [r.sample_id for r in res] == ["x", "y", "z"]
    assert (x.stats.simulations, x.stats.early_stopped, x.stats.exhausted) == (3, False, False)
    assert (y.stats.simulations, y.stats.exhausted) == (1, True)
    assert (z.stats.simulations, z.stats.early_stopped, z.best.reward) == (1, True, 2.0)


def test_every_unit_search_samples_under_the_chain_of_a_good_response():
    # Expansion "every_unit" (opt-in, not SPEC 3): the root's A-C-terminal response adds A and C as
    # a chain, so A's node is passed through and simulation 3 (which picks A, as in the SPEC run
    # above) continues the prefix P+A+C instead of P+A; that response's units and log-probs lead it.
    script = {**scenario(), P + tuple(A) + tuple(C): [s(terminal(58))] * 4}
    engine = ScriptedEngine(script)
    (res,) = search_many(engine, [task()], config(expansion="every_unit"))
    assert [[r.prefix_ids for r in call] for call in engine.sample_calls] == [
        [P], [P + tuple(B)], [P + tuple(A) + tuple(C)]]
    assert [r.max_tokens for r in engine.sample_calls[2]] == [64 - 4 - 3]
    ea, eb = res.tree.root.edges
    (ec,) = ea.child.edges
    assert (ea.n, ea.w) == (6, pytest.approx(1.0 + 0.4 + 4 * 0.5)) and (ec.n, ec.w) == (5, pytest.approx(0.4 + 4 * 0.5))
    assert (eb.n, eb.w) == (5, pytest.approx(1.6)) and len(eb.child.edges) == 2
    deep = res.omega_mcts[-1]
    assert deep.depth == 2 and deep.token_ids == tuple(A) + tuple(C) + tuple(terminal(58)) and deep.reward == 0.5
    assert res.stats.nodes == 6 and res.stats.simulations == 3


def test_a_child_whose_units_fill_max_tokens_is_a_leaf_never_sampled():
    """A root suffix cut off by max_tokens right at `</think_step>` makes a child with no token
    left: it must not be selected, which asked the engine for a one-token suffix past the limit
    and spent a simulation on responses of max_tokens + 1 tokens (found by review)."""
    full = unit(11, 12, 13, 14, 15)
    script = {P: [s(full), s(A, terminal(50))], P + tuple(A): [s(terminal(52))] * 2,
              P + tuple(full): [s([20])] * 2}
    engine = ScriptedEngine(script)
    (result,) = search_many(engine, [task()], config(b=2, k=3, max_tokens=len(full)))
    asked = [(r.prefix_ids, r.max_tokens) for call in engine.sample_calls for r in call]
    assert asked == [(P, 7), (P + tuple(A), 7 - len(A))]  # the full child is never asked for
    assert result.stats.simulations == 2 and result.stats.exhausted
    assert sorted(r.reward for r in result.omega_mcts) == [0.0, 0.9, 0.9, 1.0]


def test_a_child_holding_a_whole_suffix_the_engine_cut_for_length_is_a_leaf():
    """The engine may have less room than max_tokens (VLLMEngine cuts a request at the model's
    context). A root suffix it cut right at `</think_step>` made a child with no room: selected, it
    got B empty completions, B zero-reward responses on the path (found by review). A child of a
    suffix cut later (`A` then more) or of one that stopped keeps its room."""
    full, cut = unit(11, 12, 13, 14, 15), A + [20, 21]
    script = {P: [s(full, finish="length"), s(cut, finish="length"), s(B, terminal(50)), s(C)],
              P + tuple(A): [s(terminal(52))] * 4, P + tuple(B): [s(terminal(53))] * 4,
              P + tuple(C): [s(terminal(54))] * 4}
    engine = ScriptedEngine(script)
    (result,) = search_many(engine, [task()], config(b=4, k=5, max_tokens=64))
    asked = [r.prefix_ids for call in engine.sample_calls for r in call]
    assert sorted(asked) == sorted([P, P + tuple(A), P + tuple(B), P + tuple(C)])  # never P + full
    assert result.stats.simulations == 4 and result.stats.exhausted
    assert len(result.omega_mcts) == 16 and result.tree.num_nodes == 5


def test_config_validation():
    with pytest.raises(ValueError):
        config(prior="uniform")
    with pytest.raises(ValueError):
        config(expansion="chain")
    with pytest.raises(ValueError):
        config(b=0)
    with pytest.raises(TypeError):
        SearchConfig()  # close_step_id is required


def test_the_jobs_search_settings_reach_the_workers_search(tiny_tokenizer):
    from actor.worker import RolloutWorker
    from qsgrpo.config import JobConfig

    job = JobConfig.model_validate({"search": {"k": 3, "b": 5, "d": 4, "c_puct": 0.5, "prior": "sequence",
                                               "expansion": "every_unit", "temperature": 0.7, "top_p": 0.9,
                                               "max_tokens": 100},
                                    "group": {"g": 6, "topup_rounds": 2}, "buffer": {"hq_threshold": 1.6}})
    worker = RolloutWorker(None, None, tiny_tokenizer, job)
    c = worker.search_config
    assert (c.k, c.b, c.d, c.c_puct, c.prior, c.expansion, c.temperature, c.top_p, c.max_tokens, c.g, c.hq_threshold) == (
        3, 5, 4, 0.5, "sequence", "every_unit", 0.7, 0.9, 100, 6, 1.6)
    assert c.close_step_id == tiny_tokenizer.convert_tokens_to_ids("</think_step>")
    assert (worker.group_config.rollouts, worker.group_config.topup_rounds) == (6, 2)  # G, the job's top-up bound
    assert JobConfig().search.expansion == "first_unit"  # SPEC 3 unless a job opts in


def _grpo_worker_on_one_sample(script_for_prompt, frames=(), version=0):
    """A grpo RolloutWorker (G = 2) on a scripted engine, for one generated train sample with
    `frames`, with a tokenizer trained on its prompt: (worker, engine, sample, prompt ids, tokenizer).
    `script_for_prompt` is the queue of completions the engine answers that prompt with."""
    import dataclasses

    from actor.worker import RolloutWorker
    from driving.prompts import render_prompt
    from driving.scenes import generate_samples
    from policy.prompting import encode_prompt
    from policy.tokenizer import to_transformers, train_tokenizer
    from qsgrpo.config import JobConfig

    [sample] = generate_samples(1, 0, split="train")
    sample = dataclasses.replace(sample, input=dataclasses.replace(sample.input, frames=list(frames)))
    tokenizer = to_transformers(train_tokenizer([render_prompt(sample)] * 3, vocab_size=400))
    prompt = tuple(encode_prompt(tokenizer, sample))
    engine = ScriptedEngine({prompt: script_for_prompt}, version=version)
    job = JobConfig.model_validate({"mode": "grpo", "group": {"g": 2}})
    return RolloutWorker(engine, None, tokenizer, job), engine, sample, prompt, tokenizer


def test_a_text_policys_rollouts_send_no_frames_as_its_evaluation_does():
    """Converted real data carries frame paths (SPEC 0: V is empty only for text-only policies). A
    text policy's prompt (`encode_prompt`) names them in its text and has no image placeholders, so
    its requests carry no images: before, rollouts sent them and vLLM's text-only engine refused
    them, failing the job at its first rollout after its evaluation had run on the same samples."""
    frames = [f"/data/cam_front_{i}.jpg" for i in range(4)]
    worker, engine, sample, prompt, tokenizer = _grpo_worker_on_one_sample([s(terminal(50))] * 2, frames)
    assert all(tokenizer.decode(prompt).count(f) == 1 for f in frames)  # the text names each frame
    [group], _ = worker.rollout([sample], engine.version)
    assert [r.images for call in engine.sample_calls for r in call] == [()]
    assert len(group.members) == 2 and tuple(group.images) == ()


def test_a_worker_rolls_out_only_its_engines_version_and_a_failing_reward_scores_0_and_is_counted():
    """SPEC 6: rollouts come from pi_old, the version the engine holds; a newer or older one is
    refused. A reward that raises scores the response 0 and is counted, per call (worker docstring)."""
    from actor.worker import StaleVersionError

    worker, engine, sample, _, _ = _grpo_worker_on_one_sample([s(terminal(50))] * 4, version=5)
    for other in (4, 6):
        with pytest.raises(StaleVersionError):
            worker.rollout([sample], other)
    assert engine.sample_calls == []

    def broken(text, sample):
        raise ZeroDivisionError("a reward bug")

    worker._reward = broken
    for _ in range(2):  # the count is this call's, not the worker's so far
        [group], stats = worker.rollout([sample], 5)
        assert [m.reward for m in group.members] == [0.0, 0.0] and stats["reward_errors"] == 2
    assert worker.reward_errors == 4


def test_a_qs_grpo_worker_refuses_a_tokenizer_without_the_step_tag():
    """The search splits responses at `</think_step>` (SPEC 3): a policy whose tokenizer lacks it (a
    VLM's own, say) would never branch, so the worker says so; plain GRPO does not split."""
    from tokenizers import Tokenizer, models
    from transformers import PreTrainedTokenizerFast

    from actor.worker import RolloutWorker
    from qsgrpo.config import JobConfig

    bare = PreTrainedTokenizerFast(tokenizer_object=Tokenizer(models.WordLevel({"a": 0, "[UNK]": 1}, unk_token="[UNK]")),
                                   unk_token="[UNK]")
    with pytest.raises(ValueError, match="no </think_step> token"):
        RolloutWorker(None, None, bare, JobConfig.model_validate({"mode": "qs_grpo"}))
    RolloutWorker(None, None, bare, JobConfig.model_validate({"mode": "grpo"}))


def test_the_prefix_count_is_the_prompt_as_the_engine_ran_it():
    """A VLM prompt runs with its frames expanded, and the engine's cached count is of that prompt:
    the hit ratio's denominator is the same length (`Completion.prompt_tokens`), not the ids'."""
    import dataclasses

    class Expanding(ScriptedEngine):  # as if each prompt held frames worth 30 more tokens
        def sample(self, requests):
            return [[dataclasses.replace(c, prompt_tokens=len(r.prefix_ids) + 30) for c in out]
                    for r, out in zip(requests, super().sample(requests))]

    (res,) = search_many(Expanding(scenario(), version=7), [task()], config())
    assert res.stats.prefix_tokens == 4 * (2 + 30) + 4 * (5 + 30) + 4 * (6 + 30)
