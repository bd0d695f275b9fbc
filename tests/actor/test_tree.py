"""ReasoningTree (SPEC 3) driven directly: expected statistics, priors and PUCT computed by hand."""
import math
from types import SimpleNamespace

import pytest

from actor.tree import ReasoningTree, split_first_unit, split_units
from scripted_engine import CLOSE, META_OPEN, NEWLINE, OPEN, decode, s, terminal, unit

P = (100, 101)
A, B, C = unit(11, 12), unit(13), unit(14)
A_TEXT = "<think_step>x11 x12 </think_step>"


def comp(*parts, lp=-0.5):
    return s(*parts, lp=lp).completion(cached=0, version=0)


def tree(**kw):
    return ReasoningTree(P, close_step_id=CLOSE, **kw)


def expand_root(t, suffixes, rewards):
    edges = t.expand(t.root, suffixes)
    for e, r in zip(edges, rewards):
        t.backpropagate(t.root, e, r)
    return edges


def test_split_first_unit_takes_ids_logprobs_and_text_through_first_close():
    c = comp(A, C, terminal(50), lp=[-0.1, -0.2, -0.3, -0.4] + [-1.0] * 10)
    u = split_first_unit(c, CLOSE)
    assert u.token_ids == tuple(A) and u.text == A_TEXT
    assert u.logprobs == (-0.1, -0.2, -0.3, -0.4)


@pytest.mark.parametrize("tokens", [
    terminal(50),                           # straight to the terminal output
    [11] + [CLOSE] + terminal(50),          # no <think_step> at the start
    [OPEN, CLOSE] + terminal(50),           # empty unit
    [OPEN, META_OPEN, 11, CLOSE] + terminal(50),  # another tag inside the unit
])
def test_split_first_unit_rejects_non_units(tokens):
    assert split_first_unit(comp(tokens), CLOSE) is None


def test_a_unit_after_whitespace_is_a_unit_and_keeps_its_whitespace():
    """driving.response allows whitespace between tags, so a policy that writes a newline after each
    </think_step> starts every suffix below the root with one: that suffix's first unit is still an
    edge (before, it was refused and the search never got below depth 1), and the newline stays in
    the unit so the node's units plus a suffix are the exact response."""
    c = comp([NEWLINE], A, [NEWLINE], terminal(50), lp=[-0.7, -0.1, -0.2, -0.3, -0.4] + [-1.0] * 8)
    u = split_first_unit(c, CLOSE)
    assert u.token_ids == (NEWLINE, *A) and u.text == "\n" + A_TEXT
    assert u.logprobs == (-0.7, -0.1, -0.2, -0.3, -0.4)
    assert [v.text for v in split_units(comp(A, [NEWLINE], C, [NEWLINE], terminal(50)), CLOSE, limit=5)] == [
        A_TEXT, "\n<think_step>x14 </think_step>"]
    assert split_first_unit(comp([NEWLINE], terminal(50)), CLOSE) is None  # still no unit to split


def test_split_first_unit_rejects_token_text_disagreement():
    ids = [OPEN, 11, CLOSE] + terminal(50)
    # the text holds a second "</think_step>" the tokens do not (spelled in pieces)
    odd = SimpleNamespace(token_ids=ids, text=decode(ids) + "</think_step>", logprobs=[-0.5] * len(ids))
    assert split_first_unit(odd, CLOSE) is None


def test_expand_merges_by_exact_text_and_terminal_suffix_adds_no_edge():
    t = tree()
    c0 = comp(A, terminal(50), lp=[-0.1, -0.2, -0.3, -0.4] + [-1.0] * 7)
    c1 = comp(A, C, terminal(51), lp=-0.9)  # same first unit: merged, c0 defines the child
    c2 = comp(B, terminal(52), lp=-0.3)
    c3 = comp(terminal(53))
    edges = expand_root(t, [c0, c1, c2, c3], [1.0, 0.5, 2.0, 0.2])
    ea, eb = t.root.edges
    assert edges == [ea, ea, eb, None]
    assert [e.order for e in t.root.edges] == [0, 1] and t.num_nodes == 3
    assert ea.unit.text == A_TEXT and ea.unit.logprobs == (-0.1, -0.2, -0.3, -0.4)
    assert ea.child.prefix_ids == P + tuple(A) and ea.child.unit_ids == tuple(A)
    assert ea.child.unit_text == A_TEXT and ea.child.depth == 1
    assert (ea.n, ea.w, ea.q) == (2, 1.5, 0.75) and (eb.n, eb.w, eb.q) == (1, 2.0, 2.0)
    assert t.root.visits == 3  # the terminal-only response adds to no edge


def test_priors_geometric_and_sequence_by_hand():
    suffixes = [comp(A, terminal(50), lp=[-0.1, -0.2, -0.3, -0.4] + [-1.0] * 7),
                comp(B, terminal(52), lp=-0.3)]
    g, q = tree(prior="geometric"), tree(prior="sequence")
    expand_root(g, suffixes, [0, 0])
    expand_root(q, suffixes, [0, 0])
    pa = math.exp(-0.25) / (math.exp(-0.25) + math.exp(-0.3))  # mean log-probs -0.25, -0.3
    assert g.priors(g.root) == pytest.approx([pa, 1 - pa], abs=1e-12)
    qa = math.exp(-1.0) / (math.exp(-1.0) + math.exp(-0.9))  # sums -1.0, -0.9
    assert q.priors(q.root) == pytest.approx([qa, 1 - qa], abs=1e-12)
    with pytest.raises(ValueError):
        tree(prior="uniform")


def test_sequence_prior_survives_very_long_units():
    t = tree(prior="sequence")
    long_a = unit(*range(10, 2010))
    expand_root(t, [comp(long_a, terminal(50), lp=-1.0), comp(B, terminal(52), lp=-1.0)], [0, 0])
    assert t.priors(t.root) == pytest.approx([0.0, 1.0], abs=1e-12)  # e^-2002 vs e^-3: no 0/0
    both = tree(prior="sequence")  # every edge's score under exp's range: shifted by the top, still a softmax
    long_b = unit(*range(3000, 4000))
    expand_root(both, [comp(long_a, terminal(50), lp=-1.0), comp(long_b, terminal(52), lp=-1.0)], [0, 0])
    assert both.priors(both.root) == pytest.approx([math.exp(-1000) / (1 + math.exp(-1000)), 1.0], abs=1e-12)
    assert sum(both.priors(both.root)) == pytest.approx(1.0)


@pytest.mark.parametrize("bad, expected", [
    (math.nan, [0.0, 1.0]), (math.inf, [0.0, 1.0]),  # a non-finite edge has prior 0 ...
])
def test_a_non_finite_log_prob_gives_its_edge_prior_0_not_its_siblings_nan(bad, expected):
    """A NaN (or +inf) log-prob from the engine made every sibling's prior NaN, so no edge won the PUCT
    argmax and `select` reported an exhausted tree: the sample's search ended with K unspent (found
    by review). Such an edge now counts as -inf; with no finite edge the prior is uniform."""
    t = tree()
    expand_root(t, [comp(A, terminal(50), lp=[-0.5, bad, -0.5, -0.5] + [-1.0] * 7),
                    comp(B, terminal(52), lp=-0.3)], [0.5, 0.5])
    assert t.priors(t.root) == expected
    assert t.select() is not None and not t.is_exhausted(t.root)  # the search goes on
    both = tree()
    expand_root(both, [comp(A, terminal(50), lp=[math.nan] + [-1.0] * 10),
                       comp(B, terminal(52), lp=[-math.inf] + [-1.0] * 9)], [0.5, 0.5])
    assert both.priors(both.root) == [0.5, 0.5] and both.select() is not None  # ... and none finite: uniform


@pytest.mark.parametrize("b_logprob, expected", [(-0.5, "B"), (-3.0, "A")])
def test_puct_choice_by_hand(b_logprob, expected):
    t = tree()
    suffixes = [comp(A, terminal(50)), comp(A, terminal(51)), comp(A, terminal(52)),
                comp(B, terminal(53), lp=b_logprob)]
    expand_root(t, suffixes, [1.0, 1.0, 1.0, 0.8])
    # A: N=3, Q=1, mean lp -0.5; B: N=1, Q=0.8, mean lp b_logprob; N(root) = 4
    pa = math.exp(-0.5) / (math.exp(-0.5) + math.exp(b_logprob))
    score_a = 1.0 + 1.5 * pa * math.sqrt(4) / (1 + 3)
    score_b = 0.8 + 1.5 * (1 - pa) * math.sqrt(4) / (1 + 1)
    assert t.puct_scores(t.root) == pytest.approx([score_a, score_b], abs=1e-12)
    chosen = t.select()
    assert chosen is {"A": t.root.edges[0], "B": t.root.edges[1]}[expected].child
    assert (score_b > score_a) == (expected == "B")


@pytest.mark.parametrize("first", ["A", "B"])
def test_puct_ties_go_to_first_created_edge(first):
    t = tree()
    units = {"A": A, "B": unit(15, 16)}  # same length and log-probs: equal priors
    order = [first, "B" if first == "A" else "A"]
    expand_root(t, [comp(units[k], terminal(50)) for k in order], [1.0, 1.0])
    scores = t.puct_scores(t.root)
    assert scores[0] == scores[1]
    assert t.select() is t.root.edges[0].child
    assert t.root.edges[0].unit.token_ids == tuple(units[first])


def test_backpropagation_covers_the_whole_path_undiscounted():
    t = tree()
    ea, eb = [e for e in expand_root(t, [comp(A, terminal(50)), comp(B, terminal(51))], [1.0, 0.5])]
    node = t.select()
    assert node is ea.child  # Q 1.0 vs 0.5, equal priors and visits
    edges = t.expand(node, [comp(C, terminal(52)), comp(terminal(53))])
    t.backpropagate(node, edges[0], 3.0)
    t.backpropagate(node, edges[1], 0.0)
    ec = node.edges[0]
    assert edges == [ec, None] and ec.child.prefix_ids == P + tuple(A) + tuple(C)
    assert ec.child.unit_text == A_TEXT + "<think_step>x14 </think_step>"
    assert (ea.n, ea.w) == (3, 4.0) and (ec.n, ec.w) == (1, 3.0) and (eb.n, eb.w) == (1, 0.5)
    assert t.path(ec.child) == [ea, ec]
    with pytest.raises(ValueError):
        t.backpropagate(t.root, ec, 1.0)  # ec does not leave the root


def test_exhausted_child_is_skipped_even_with_the_best_score():
    t = tree()
    ea, eb = expand_root(t, [comp(A, terminal(50)), comp(B, terminal(51))], [2.0, 0.1])
    assert t.select() is ea.child
    t.expand(ea.child, [comp(terminal(52))])  # sampled, no child edges: nothing new below A
    t.backpropagate(ea.child, None, 2.0)
    scores = t.puct_scores(t.root)
    assert scores[0] > scores[1] and t.is_exhausted(ea.child)
    assert t.select() is eb.child and not t.exhausted
    with pytest.raises(ValueError):
        t.expand(ea.child, [comp(terminal(52))])


def test_depth_limit_adds_no_edges_and_exhausts_the_tree():
    t = tree(max_depth=1)
    (ea,) = expand_root(t, [comp(A, C, terminal(50))], [1.0])
    assert t.select() is ea.child and ea.child.depth == 1
    assert t.expand(ea.child, [comp(C, terminal(51)), comp(B, terminal(52))]) == [None, None]
    assert ea.child.edges == [] and t.num_nodes == 2
    assert t.exhausted and t.select() is None


def test_root_with_only_terminal_suffixes_is_exhausted():
    t = tree()
    assert not t.exhausted and t.select() is t.root
    expand_root(t, [comp(terminal(50)), comp(terminal(51))], [1.0, 2.0])
    assert t.root.edges == [] and t.root.visits == 0
    assert t.exhausted and t.select() is None


# ------------------------------------------- expansion "every_unit" (opt-in, not SPEC 3: actor.tree)
def test_split_units_splits_each_unit_off_what_the_previous_left():
    c = comp(A, C, B, terminal(50), lp=[-0.1, -0.2, -0.3, -0.4] + [-0.5] * 3 + [-0.6] * 3 + [-1.0] * 7)
    units = split_units(c, CLOSE, limit=5)
    assert [u.token_ids for u in units] == [tuple(A), tuple(C), tuple(B)]
    assert [u.text for u in units] == [A_TEXT, "<think_step>x14 </think_step>", "<think_step>x13 </think_step>"]
    assert units[0].logprobs == (-0.1, -0.2, -0.3, -0.4) and units[2].logprobs == (-0.6,) * 3
    assert split_units(c, CLOSE, limit=2) == units[:2] and split_units(comp(terminal(50)), CLOSE, limit=5) == []


def test_every_unit_grows_chains_and_leaves_only_their_deepest_node_open():
    t = tree(expansion="every_unit")
    c0, c1, c2 = comp(A, C, terminal(50)), comp(A, terminal(51)), comp(B, terminal(52))
    e_c, e_a, e_b = expand_root(t, [c0, c1, c2], [2.0, 1.0, 0.1])
    ea, eb = t.root.edges
    assert (e_a, e_b) == (ea, eb) and ea.child.edges == [e_c] and t.num_nodes == 4
    assert e_c.child.prefix_ids == P + tuple(A) + tuple(C) and e_c.child.depth == 2
    assert e_c.child.unit_text == A_TEXT + "<think_step>x14 </think_step>"
    # each reward goes along the whole chain: A got 2.0 (via C) and 1.0, C only 2.0
    assert (ea.n, ea.w) == (2, 3.0) and (e_c.n, e_c.w) == (1, 2.0) and (eb.n, eb.w) == (1, 0.1)
    assert ea.child.expanded and not e_c.child.expanded and not eb.child.expanded
    # root: A = 1.5 + 1.5 * 0.5 * sqrt(3) / 3 beats B = 0.1 + 1.5 * 0.5 * sqrt(3) / 2; A's node is
    # passed through (never sampled itself): selection lands on the chain's open end
    assert t.puct_scores(t.root) == pytest.approx([1.5 + 0.75 * math.sqrt(3) / 3, 0.1 + 0.75 * math.sqrt(3) / 2])
    node = t.select()
    assert node is e_c.child
    (e_d,) = t.expand(node, [comp(unit(15), terminal(53))])
    t.backpropagate(node, e_d, 3.0)
    assert t.path(e_d.child) == [ea, e_c, e_d] and (ea.n, e_c.n, e_d.n) == (3, 2, 1) and ea.w == 6.0
    with pytest.raises(ValueError):
        t.backpropagate(eb.child, e_c, 1.0)  # that chain does not start at B's node


def test_every_unit_chains_stop_at_the_depth_limit():
    t = tree(expansion="every_unit", max_depth=2)
    (deepest,) = expand_root(t, [comp(A, C, B, terminal(50))], [1.0])
    assert deepest.child.depth == 2 and deepest.child.edges == [] and t.num_nodes == 3
    assert t.select() is deepest.child
    assert t.expand(deepest.child, [comp(B, terminal(51))]) == [None]
    assert t.exhausted and t.select() is None


def test_unknown_expansion_is_refused():
    with pytest.raises(ValueError, match="expansion"):
        tree(expansion="all")
