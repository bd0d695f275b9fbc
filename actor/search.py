"""The MCTS driver (SPEC 3): advances many samples' searches together, one engine call per round.

`search_many(engine, tasks, config)` runs, for every task, at most K simulations of
selection -> expansion + rollout -> backpropagation on an `actor.tree.ReasoningTree`. In each
simulation round every still-running sample selects one node, and all those nodes go to the
engine in ONE `engine.sample` call (one `SampleRequest` of n = B per node, continuing the node's
token prefix so the engine's prefix cache serves it). Rewards are injected: each task carries a
`score(text) -> float`; this module knows nothing about driving, buffers or groups.

Contracts and settled points:
- A response is the node's units + the suffix: its token ids, text and per-token log-probs are
  the node's (from the completions that created its edges) followed by the suffix's, so its
  confidence C(tau) is the mean log-prob over ALL response tokens (SPEC 5).
- Omega_mcts holds every response of the search in generation order (duplicates included: the
  paper deduplicates after the search); Omega_root those sampled from the root. The early-stop test
  after each simulation is |Omega_mcts| > G (this multiset count) and max r >= delta_hq (SPEC 3).
- A sample's search ends at K simulations, at early stop, or when its tree is exhausted; ended
  samples drop out of later batches.
- `max_tokens` bounds the whole response: a node's suffix gets what its units left. A child whose
  units already fill `max_tokens` (a suffix cut off right at `</think_step>`) is a leaf: marked
  expanded when it is made, so selection never spends a simulation on a node with no token left.
  So is a child made of a whole suffix that the engine ended for its length: the engine may have
  less room than the budget (`VLLMEngine` cuts a request at the model's context), and such a child
  was selected, given B empty completions, and scored B zero-reward responses (found by review).
- Stats: `cached_prefix_tokens` sums `Completion.cached_tokens`; `prefix_tokens` sums the length of
  the prefix each completion continued, as the engine counted it (`Completion.prompt_tokens`: a VLM
  prompt's frames expand, and the cached count is of the expanded prompt), so their ratio is the
  prefix-cache hit rate.
- tau*_mcts = the highest-reward response of Omega_mcts; on ties the earliest generated.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable, Sequence

from actor.engine import Completion, RolloutEngine, SampleRequest
from actor.tree import EXPANSIONS, PRIORS, Node, ReasoningTree


@dataclass(frozen=True, kw_only=True)
class SearchConfig:
    """Search budget and sampling. Defaults are SPEC 3's; `close_step_id` is the tokenizer's."""

    close_step_id: int  # token id of `</think_step>`
    k: int = 6  # simulations per sample
    b: int = 8  # suffixes per expansion
    d: int = 5  # maximum depth in units
    c_puct: float = 1.5
    g: int = 8  # group size (early-stop count)
    hq_threshold: float = 1.8  # delta_hq
    temperature: float = 1.0
    top_p: float = 1.0
    max_tokens: int = 256  # whole-response budget
    prior: str = "geometric"  # or "sequence"
    expansion: str = "first_unit"  # SPEC 3; "every_unit" is the opt-in chain rule (actor.tree)

    def __post_init__(self):
        if min(self.k, self.b, self.g, self.max_tokens) < 1 or self.d < 0:
            raise ValueError("k, b, g, max_tokens must be >= 1 and d >= 0")
        if self.prior not in PRIORS:
            raise ValueError(f"prior must be one of {PRIORS}, got {self.prior!r}")
        if self.expansion not in EXPANSIONS:
            raise ValueError(f"expansion must be one of {EXPANSIONS}, got {self.expansion!r}")


@dataclass(frozen=True)
class SearchTask:
    """One sample to search: root prompt ids, a reward callable, optional frames."""

    sample_id: str
    prompt_ids: tuple[int, ...]
    score: Callable[[str], float]
    images: tuple[str, ...] = ()


@dataclass(frozen=True)
class Response:
    """A complete response (prompt excluded) with its reward and per-token raw log-probs."""

    token_ids: tuple[int, ...]
    text: str
    reward: float
    logprobs: tuple[float, ...]
    version: int
    depth: int = 0  # units of the node it was sampled from

    @property
    def confidence(self) -> float:
        """C(tau): mean token log-prob over the response tokens (-inf for an empty response)."""
        return sum(self.logprobs) / len(self.logprobs) if self.logprobs else float("-inf")


@dataclass
class SearchStats:
    simulations: int = 0
    nodes: int = 1
    generated_tokens: int = 0
    cached_prefix_tokens: int = 0
    prefix_tokens: int = 0
    best_reward: float | None = None
    early_stopped: bool = False
    exhausted: bool = False  # the tree could yield nothing new when the search ended


@dataclass
class SearchResult:
    sample_id: str
    best: Response | None  # tau*_mcts
    omega_mcts: list[Response]
    omega_root: list[Response]
    stats: SearchStats
    tree: ReasoningTree = field(repr=False)


def best_response(responses: Sequence[Response]) -> Response | None:
    """Highest reward; the earliest on ties."""
    best = None
    for r in responses:
        if best is None or r.reward > best.reward:
            best = r
    return best


def make_response(node_ids: Sequence[int], node_logprobs: Sequence[float], node_text: str,
                  completion: Completion, reward: float, depth: int = 0) -> Response:
    """Join a node's units and a sampled suffix into one response."""
    return Response(token_ids=tuple(node_ids) + tuple(completion.token_ids),
                    text=node_text + completion.text, reward=float(reward),
                    logprobs=tuple(node_logprobs) + tuple(float(x) for x in completion.logprobs),
                    version=completion.version, depth=depth)


class _Search:
    """One sample's running search: its tree, Omega sets and stats."""

    def __init__(self, task: SearchTask, config: SearchConfig):
        self.task, self.config = task, config
        self.tree = ReasoningTree(task.prompt_ids, config.close_step_id, config.d, config.c_puct, config.prior,
                                  config.expansion)
        self.omega_mcts: list[Response] = []
        self.omega_root: list[Response] = []
        self.stats = SearchStats()
        self.done = False

    def request(self, node: Node) -> SampleRequest:
        c = self.config
        budget = c.max_tokens - len(node.unit_ids)
        if budget < 1:  # `absorb` closes such nodes, so selection cannot return one
            raise AssertionError(f"node with {len(node.unit_ids)} tokens of units selected, "
                                 f"max_tokens={c.max_tokens}")
        return SampleRequest(prefix_ids=node.prefix_ids, n=c.b, max_tokens=budget,
                             temperature=c.temperature, top_p=c.top_p, images=self.task.images)

    def absorb(self, node: Node, completions: Sequence[Completion]) -> None:
        """Expansion bookkeeping, scoring and backpropagation of one simulation."""
        edges = self.tree.expand(node, completions)
        for completion, edge in zip(completions, edges):
            if edge is not None and self._no_room_below(node, edge.child, completion):
                edge.child.expanded = True
        for completion, edge in zip(completions, edges):
            text = node.unit_text + completion.text
            response = make_response(node.unit_ids, node.unit_logprobs, node.unit_text, completion,
                                     self.task.score(text), node.depth)
            self.omega_mcts.append(response)
            if node is self.tree.root:
                self.omega_root.append(response)
            self.tree.backpropagate(node, edge, response.reward)
            self.stats.generated_tokens += len(completion.token_ids)
            self.stats.cached_prefix_tokens += completion.cached_tokens
            self.stats.prefix_tokens += (len(node.prefix_ids) if completion.prompt_tokens is None
                                         else completion.prompt_tokens)
        self.stats.simulations += 1
        best = best_response(self.omega_mcts)
        self.stats.best_reward = None if best is None else best.reward
        if len(self.omega_mcts) > self.config.g and best is not None and best.reward >= self.config.hq_threshold:
            self.stats.early_stopped = True
            self.done = True
        if self.stats.simulations >= self.config.k:
            self.done = True

    def _no_room_below(self, node: Node, child: Node, completion: Completion) -> bool:
        """Whether `child` has no token left for a suffix (module docstring): its units fill
        `max_tokens`, or they hold all of `completion`, which the engine ended for its length."""
        if len(child.unit_ids) >= self.config.max_tokens:
            return True
        whole = len(child.unit_ids) - len(node.unit_ids) >= len(completion.token_ids)
        return completion.finish_reason == "length" and whole

    def result(self) -> SearchResult:
        self.stats.nodes = self.tree.num_nodes
        self.stats.exhausted = self.tree.exhausted
        return SearchResult(self.task.sample_id, best_response(self.omega_mcts), self.omega_mcts,
                            self.omega_root, self.stats, self.tree)


def search_many(engine: RolloutEngine, tasks: Sequence[SearchTask], config: SearchConfig) -> list[SearchResult]:
    """Run every task's search; each simulation round is one batched `engine.sample` call."""
    searches = [_Search(task, config) for task in tasks]
    while True:
        picked = []
        for s in searches:
            if s.done:
                continue
            node = s.tree.select()
            if node is None:
                s.done = True  # exhausted tree
            else:
                picked.append((s, node))
        if not picked:
            break
        outputs = engine.sample([s.request(node) for s, node in picked])
        if len(outputs) != len(picked):
            raise RuntimeError(f"engine returned {len(outputs)} results for {len(picked)} requests")
        for (s, node), completions in zip(picked, outputs):
            s.absorb(node, completions)
    return [s.result() for s in searches]
