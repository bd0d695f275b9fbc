"""The reasoning tree of the quality-guided MCTS (SPEC 3): a plain data structure, no engine.

A **node** is the prompt plus k >= 0 complete ``<think_step>`` units (the root has k = 0). It carries
its token-id prefix (prompt ids + the unit ids along its path) so that an expansion asks the engine
to continue exactly that prefix and the engine's prefix cache serves it, plus the path's unit text
and per-token log-probs (taken from the completion that created each edge), so a response sampled
from a deep node can be written out in full and its confidence taken over all its tokens.
An **edge** is one unit (its exact text) with N, W, Q = W/N (all 0 when created) and a prior.

This module knows the statistics, PUCT and the bookkeeping of expansion and backpropagation.
It never samples: the caller (actor.search) asks an engine for suffixes, scores them, and hands
them back here. It knows nothing about rewards beyond the numbers it is given.

Settled points (SPEC 3 leaves them open):
- A node is *expanded* once it has been sampled from; selection never samples it again.
  Child edges are added only below depth D, so a node at depth D is sampled once and then exhausted.
- A node's subtree is *exhausted* when it is expanded and every child is exhausted (in particular,
  expanded with no child edges). Selection skips exhausted children; an exhausted root ends the search.
- N(s) in the PUCT term sums N(s,u) over all of s's edges, exhausted ones included; the prior is
  normalised over all of s's edges too. Only the argmax is restricted to non-exhausted edges.
- Tie-breaking: among equal PUCT scores the first-created edge wins (strict ``>`` over creation
  order), so the search is deterministic given its inputs.
- Splitting a suffix: its first newly generated unit ends at the first ``close_step_id`` token; the
  unit's text is the suffix text through the first ``</think_step>``. Both must agree (the same
  number of close tokens and close strings in the suffix) and the unit must be a well-formed,
  non-empty ``<think_step>...</think_step>`` with no other format tag inside, after any whitespace
  (which driving.response allows between tags, so a policy that writes a newline after each
  ``</think_step>`` starts every suffix below the root with it); otherwise the suffix adds no edge
  (it is still a scored response). The leading whitespace stays in the unit's ids and text, so a
  node's units plus a suffix are still the exact response. Edges merge by exact unit text; the
  first completion's token ids and log-probs define the child.

Expansion rule (`expansion`): "first_unit" is SPEC 3's, above. "every_unit" is NOT SPEC 3 (an
opt-in measured for issue 6 item 3, docs/RESULTS.md): every complete unit of a suffix, up to depth
D, becomes a node, as a chain below the sampled node (each unit split off what the previous one
left, by the rules above; merging by exact text as before). The chain's inner nodes count as
expanded (selection passes through them without sampling them); only its deepest node stays open,
so selection can descend along a good response's own reasoning and sample new meta-actions and
answers under it. `expand` then returns each suffix's deepest edge, and backpropagation adds the
reward along the whole path root -> deepest edge.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Protocol, Sequence

from driving.response import FORMAT_TAGS, STEP_CLOSE, STEP_OPEN

PRIORS = ("geometric", "sequence")
EXPANSIONS = ("first_unit", "every_unit")  # SPEC 3's rule; the opt-in chain rule (module docstring)


class Suffix(Protocol):
    """What the tree needs of a sampled continuation (actor.engine.Completion satisfies it)."""

    token_ids: Sequence[int]
    text: str
    logprobs: Sequence[float]


@dataclass(frozen=True)
class Unit:
    """The first new reasoning unit of a suffix: its ids, their log-probs and its exact text."""

    token_ids: tuple[int, ...]
    logprobs: tuple[float, ...]
    text: str


@dataclass(eq=False)
class Node:
    """Prompt + `depth` complete units. `unit_*` hold the path's units (the response so far)."""

    depth: int
    prefix_ids: tuple[int, ...]
    unit_ids: tuple[int, ...] = ()
    unit_logprobs: tuple[float, ...] = ()
    unit_text: str = ""
    parent_edge: "Edge | None" = None
    edges: list["Edge"] = field(default_factory=list)
    expanded: bool = False

    @property
    def visits(self) -> int:
        """N(s) = sum over s's edges of N(s, u)."""
        return sum(e.n for e in self.edges)

    def edge(self, text: str) -> "Edge | None":
        return next((e for e in self.edges if e.unit.text == text), None)


@dataclass(eq=False)
class Edge:
    """One unit u below `parent`; `child` = parent + u. `order` = creation rank among siblings."""

    parent: Node
    child: Node
    unit: Unit
    order: int
    n: int = 0
    w: float = 0.0

    @property
    def q(self) -> float:
        return self.w / self.n if self.n else 0.0

    @property
    def mean_logprob(self) -> float:
        return sum(self.unit.logprobs) / len(self.unit.logprobs)

    @property
    def sum_logprob(self) -> float:
        return float(sum(self.unit.logprobs))


def split_first_unit(suffix: Suffix, close_step_id: int) -> Unit | None:
    """The first complete unit of `suffix`, or None if it adds no edge (module docstring)."""
    ids = list(suffix.token_ids)
    if close_step_id not in ids:
        return None
    if ids.count(close_step_id) != suffix.text.count(STEP_CLOSE):
        return None  # token and text disagree (a tag spelled in pieces): no trustworthy split
    end = ids.index(close_step_id) + 1
    text = suffix.text[: suffix.text.index(STEP_CLOSE) + len(STEP_CLOSE)]
    tagged = text.lstrip()  # whitespace before the tag is the policy's own layout: it stays in the unit
    body = tagged[len(STEP_OPEN): -len(STEP_CLOSE)]
    if not tagged.startswith(STEP_OPEN) or not body.strip() or any(t in body for t in FORMAT_TAGS):
        return None
    return Unit(tuple(ids[:end]), tuple(float(x) for x in suffix.logprobs[:end]), text)


@dataclass(frozen=True)
class _Rest:
    """What is left of a suffix after its leading units (a `Suffix`)."""

    token_ids: tuple[int, ...]
    text: str
    logprobs: tuple[float, ...]


def split_units(suffix: Suffix, close_step_id: int, limit: int) -> list[Unit]:
    """The leading complete units of `suffix`, at most `limit`: `split_first_unit` applied to what
    each previous unit left, until it finds none."""
    units: list[Unit] = []
    rest = _Rest(tuple(suffix.token_ids), suffix.text, tuple(suffix.logprobs))
    while len(units) < limit and (unit := split_first_unit(rest, close_step_id)) is not None:
        units.append(unit)
        k = len(unit.token_ids)
        rest = _Rest(rest.token_ids[k:], rest.text[len(unit.text):], rest.logprobs[k:])
    return units


class ReasoningTree:
    """One sample's search tree: statistics, priors, PUCT selection, expansion, backpropagation."""

    def __init__(self, prompt_ids: Sequence[int], close_step_id: int, max_depth: int = 5,
                 c_puct: float = 1.5, prior: str = "geometric", expansion: str = "first_unit"):
        if prior not in PRIORS:
            raise ValueError(f"prior must be one of {PRIORS}, got {prior!r}")
        if expansion not in EXPANSIONS:
            raise ValueError(f"expansion must be one of {EXPANSIONS}, got {expansion!r}")
        if max_depth < 0:
            raise ValueError(f"max_depth must be >= 0, got {max_depth}")
        self.root = Node(depth=0, prefix_ids=tuple(prompt_ids))
        self.close_step_id = close_step_id
        self.max_depth = max_depth
        self.c_puct = c_puct
        self.prior = prior
        self.expansion = expansion
        self._nodes = 1

    @property
    def num_nodes(self) -> int:
        return self._nodes

    @property
    def exhausted(self) -> bool:
        """True when no node can yield anything new: the search must end."""
        return self.is_exhausted(self.root)

    def is_exhausted(self, node: Node) -> bool:
        return node.expanded and all(self.is_exhausted(e.child) for e in node.edges)

    def priors(self, node: Node) -> list[float]:
        """P_old(u|s) for s's edges in creation order: softmax of mean (geometric) or sum log-probs.

        A non-finite score (a NaN or +inf log-prob from the engine) counts as -inf, probability 0, and
        if no edge's is finite the prior is uniform: one such edge made every sibling's prior NaN, so
        no edge won the PUCT argmax and the sample's search ended as if its tree were exhausted
        (found by review)."""
        if not node.edges:
            return []
        scores = [e.mean_logprob if self.prior == "geometric" else e.sum_logprob for e in node.edges]
        scores = [s if math.isfinite(s) else -math.inf for s in scores]
        top = max(scores)
        if top == -math.inf:
            return [1.0 / len(scores)] * len(scores)
        weights = [math.exp(s - top) for s in scores]
        total = sum(weights)
        return [w / total for w in weights]

    def puct_scores(self, node: Node) -> list[float]:
        """Q + c_puct * P * sqrt(max(N(s), 1)) / (1 + N(s,u)) for s's edges in creation order."""
        root_n = math.sqrt(max(node.visits, 1))
        return [e.q + self.c_puct * p * root_n / (1 + e.n) for e, p in zip(node.edges, self.priors(node))]

    def best_edge(self, node: Node) -> Edge | None:
        """argmax PUCT over non-exhausted edges; ties go to the first-created edge."""
        best, best_score = None, -math.inf
        for edge, score in zip(node.edges, self.puct_scores(node)):
            if not self.is_exhausted(edge.child) and score > best_score:
                best, best_score = edge, score
        return best

    def select(self) -> Node | None:
        """Descend by PUCT to the first node not yet expanded; None when the tree is exhausted."""
        node = self.root
        while node.expanded:
            edge = self.best_edge(node)
            if edge is None:
                return None
            node = edge.child
        return node

    def path(self, node: Node) -> list[Edge]:
        """The edges root -> ... -> node."""
        edges = []
        while node.parent_edge is not None:
            edges.append(node.parent_edge)
            node = node.parent_edge.parent
        return edges[::-1]

    def expand(self, node: Node, suffixes: Sequence[Suffix]) -> list[Edge | None]:
        """Mark `node` sampled and add/merge child edges; per suffix its new edge or None.

        None means the suffix went straight to the terminal output (or the node is at depth D):
        the response is still kept and scored by the caller, and backpropagated along the path.
        With expansion "every_unit" the edge returned is the deepest of the suffix's chain.
        """
        if node.expanded:
            raise ValueError("node was already expanded; select() returns only unexpanded nodes")
        node.expanded = True
        if node.depth >= self.max_depth:
            return [None] * len(suffixes)
        if self.expansion == "first_unit":
            return [self._edge_for(node, split_first_unit(s, self.close_step_id)) for s in suffixes]
        return [self._chain(node, s) for s in suffixes]

    def _chain(self, node: Node, suffix: Suffix) -> Edge | None:
        """Every unit of `suffix` as a chain of edges below `node`; the deepest edge, or None."""
        edge = None
        for unit in split_units(suffix, self.close_step_id, self.max_depth - node.depth):
            if edge is not None:
                edge.child.expanded = True  # inside the chain: selection passes through it
            edge = self._edge_for(node if edge is None else edge.child, unit)
        return edge

    def _edge_for(self, node: Node, unit: Unit | None) -> Edge | None:
        if unit is None:
            return None
        edge = node.edge(unit.text)
        if edge is None:
            child = Node(depth=node.depth + 1, prefix_ids=node.prefix_ids + unit.token_ids,
                         unit_ids=node.unit_ids + unit.token_ids,
                         unit_logprobs=node.unit_logprobs + unit.logprobs,
                         unit_text=node.unit_text + unit.text)
            edge = Edge(parent=node, child=child, unit=unit, order=len(node.edges))
            child.parent_edge = edge
            node.edges.append(edge)
            self._nodes += 1
        return edge

    def backpropagate(self, node: Node, edge: Edge | None, reward: float) -> None:
        """Add `reward`, undiscounted, to every edge root -> node (-> edge): N += 1, W += r.
        `edge` is what `expand` returned for the response: it leaves `node` ("first_unit"), or it
        ends a chain that starts at `node` ("every_unit"), whose edges all get the reward too."""
        path = self.path(edge.child if edge is not None else node)
        if edge is not None:
            starts = [edge] if self.expansion == "first_unit" else path
            if not any(e.parent is node for e in starts):
                raise ValueError("edge does not leave node")
        for e in path:
            e.n += 1
            e.w += float(reward)
