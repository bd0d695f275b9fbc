"""The learner over several processes: data parallel, parameters sharded with FSDP2.

`ShardedLearner` is a `learner.learner.Learner` in each rank of an initialised torch.distributed
process group (gloo on CPUs, NCCL on GPUs). Policy and reference are sharded with `fully_shard`
(each decoder layer of the language model is a unit, `units_of`; the root unit holds the rest:
embeddings, final norm, head, a VLM's vision tower), AdamW holds only the local shards, so a
policy and its optimiser state that do not fit one device fit the group. The models may come on
the CPU (only the shards go to the device), or on the meta device with their weights on rank 0
alone (`ShardedLearner.from_pretrained`: one copy in host memory for the whole group, in the
checkpoint's own bfloat16 where it is stored so, `stored_dtype`).

Contracts (on top of the Learner's):
- Every rank is given the whole mini-batch; rank r takes the r-th of `world` contiguous shares of
  its groups, as equal as possible (earlier shares one larger). Each pass runs as many forwards
  on every rank, so the collectives match: a rank with a smaller share
  (or none, with fewer groups than ranks) also runs its missing passes on the mini-batch's first
  group, with zero weight in the loss.
- `ref_logprobs` / `old_logprobs` return the log-probs of the rank's own share, and `update` takes
  those back (per rank, as the Ray learner hands them).
- The loss is the Learner's: per-group losses averaged over the whole mini-batch. Rank r
  backpropagates the sum of its groups' losses times `world / n_groups`, and FSDP averages the
  gradients over the `world` ranks, so the step equals the one-process step up to float rounding
  (reduction order). Metrics are merged over all groups, in mini-batch order, on every rank.
- A VLM's vision tower is in the root unit and every pass gives it a gradient (`_Passes`), so a
  rank whose share has no frames runs the same collectives as one whose share has some; where no
  group of the mini-batch has frames the tower's gradients are dropped before the step, as one
  process never makes them (no AdamW step, decay or state for it).
- NaN/inf guard: a rank that sees non-finite inputs or loss still runs its passes and its
  backward (the collectives must match); the ranks then agree (an all-reduce) to skip the step,
  with the reason "inputs" if any rank saw such inputs, else "loss"; the gradient norm is the
  group's and the same on every rank, so a "grad_norm" skip is common too.
- `state()`, `export_weights()` and `cpu_policy()` are collectives: every rank must call them. Rank 0
  gets the whole (unsharded, CPU) value, in the one-process Learner's format (optimiser state keyed
  by parameter index), other ranks an empty one: a checkpoint loads into any number of ranks,
  one included. `load_state` takes that whole state on every rank and keeps its shards.
"""
from __future__ import annotations

import contextlib
import copy
import datetime
from typing import Iterator, Sequence

import torch
import torch.distributed as dist

from learner.algos import merge_stats, policy_loss
from learner.learner import Learner, LearnerSettings, TrainGroup, teacher_forced_pass


class _Passes(torch.nn.Module):
    """The FSDP root around a model: its forward is one teacher-forced pass, so the root unit's
    parameters (those in no decoder-layer unit) are gathered around the whole pass.

    `frame_names`: the root parameters a pass uses only when its group has frames (a VLM's vision
    tower, `frame_parameters`). With grad on, the pass's log-probs get 0 times one element of each
    added: the same values, but each gets a gradient (0 where unused), so every rank reduce-scatters
    the same tensors whether its share has frames or not. (`ShardedLearner._step` then drops those
    gradients where no group of the mini-batch had frames, as one process would never have made them.)"""

    def __init__(self, inner: torch.nn.Module, frame_names: Sequence[str]):
        super().__init__()
        self.inner = inner
        self.frame_names = list(frame_names)

    def forward(self, batch):
        logp, mask = teacher_forced_pass(self.inner, batch)
        if torch.is_grad_enabled() and self.frame_names:
            touched = [self.inner.get_parameter(name) for name in self.frame_names]
            logp = logp + 0.0 * sum(p.reshape(-1)[0] for p in touched if p.requires_grad)
        return logp, mask


PREFIX = "inner."


def _decoder(model: torch.nn.Module) -> torch.nn.Module:
    return model.get_decoder() if hasattr(model, "get_decoder") else model


def units_of(model: torch.nn.Module) -> list[torch.nn.Module]:
    """The modules that are FSDP units of their own: those of a class in `_no_split_modules`
    inside the language model (`get_decoder()`), which every pass runs once each. A VLM's vision
    blocks stay in the root unit: a group without frames does not run them, and a unit that one
    rank runs and another does not would desynchronise the ranks' collectives."""
    classes = set(getattr(model, "_no_split_modules", None) or ())
    return [m for m in _decoder(model).modules() if type(m).__name__ in classes]


def frame_parameters(model: torch.nn.Module) -> list[str]:
    """Names of the parameters outside the language model and its output head: a VLM's vision
    tower and projector, which only a group with frames uses (none for a text policy)."""
    text = {id(p) for p in _decoder(model).parameters()} | {id(p) for p in model.get_output_embeddings().parameters()}
    return [name for name, p in model.named_parameters() if id(p) not in text]


def shard(model: torch.nn.Module, mesh, compute_dtype: str = "float32") -> _Passes:
    """`model` sharded in place over `mesh` (moved to its device unit by unit, so the whole model
    is never there at once): one unit per module of `units_of(model)`, the rest in the root unit;
    returns the root, whose forward(batch) gives (log-probs, mask).
    `compute_dtype` bfloat16: FSDP gathers the parameters for each pass as bfloat16 copies (the
    shards, their gradients and the gradient reduction stay float32)."""
    from torch.distributed.fsdp import MixedPrecisionPolicy, fully_shard

    policy = MixedPrecisionPolicy(param_dtype=torch.bfloat16 if compute_dtype == "bfloat16" else None,
                                  reduce_dtype=torch.float32)
    frame_names = frame_parameters(model)
    for module in units_of(model):
        fully_shard(module, mesh=mesh, mp_policy=policy)
    root = _Passes(model, frame_names)
    fully_shard(root, mesh=mesh, mp_policy=policy)
    return root


@contextlib.contextmanager
def host_group(rank: int, world: int, port: int, backend: str = "gloo", timeout_s: float = 600) -> Iterator[None]:
    """This process as rank `rank` of a `world`-process group on one host (TCP rendezvous on
    127.0.0.1:`port`, which rank 0 listens on), destroyed on exit. A collective that a rank never
    joins fails after `timeout_s` instead of hanging. (A Ray job's ranks join theirs through
    services.ray_learner, on rank 0's node address.)"""
    dist.init_process_group(backend, init_method=f"tcp://127.0.0.1:{port}", rank=rank, world_size=world,
                            timeout=datetime.timedelta(seconds=timeout_s))
    try:
        yield
    finally:
        dist.destroy_process_group()


def stored_dtype(model_dir: str) -> torch.dtype:
    """bfloat16 or float16 where every floating tensor of the checkpoint's weights is stored in it,
    else float32 (mixed dtypes, float32 or wider, weights not in safetensors): the dtype in which a
    float32 model can be read from the dir with nothing lost. The weights are the files
    transformers loads: `model.safetensors`, else those that `model.safetensors.index.json` maps
    (other files in the dir do not count). Reads their headers only (a config's `dtype` may not say
    what the files hold)."""
    import json
    from pathlib import Path

    from safetensors import safe_open

    root = Path(model_dir)
    if (root / "model.safetensors").exists():
        files = [root / "model.safetensors"]
    elif (root / "model.safetensors.index.json").exists():
        index = json.loads((root / "model.safetensors.index.json").read_text())
        files = [root / name for name in sorted(set(index["weight_map"].values()))]
    else:
        files = []
    stored = set()
    for path in files:
        with safe_open(path, "pt") as tensors:
            stored |= {tensors.get_slice(name).get_dtype() for name in tensors.keys()}
    floating = {kind for kind in stored if kind.startswith(("F", "BF"))}  # F64 ... F8_*, BF16
    if floating == {"BF16"}:
        return torch.bfloat16
    return torch.float16 if floating == {"F16"} else torch.float32


def share_bounds(n: int, world: int, rank: int) -> tuple[int, int]:
    """[start, stop) of rank's share of n groups: `world` contiguous shares, the first `n % world`
    one larger (a rank past the groups gets an empty one)."""
    size, extra = divmod(n, world)
    start = rank * size + min(rank, extra)
    return start, start + size + (rank < extra)


def _receive(root: _Passes, source: torch.nn.Module | None, device: torch.device) -> None:
    """Fill a model sharded on the meta device from rank 0's whole `source` (None on the others):
    storage for the shards on `device`, then each parameter scattered from rank 0 (torch's full
    state-dict loader, broadcast from rank 0) and each buffer broadcast whole (FSDP shards only
    parameters; RoPE's inv_freq is in no state dict)."""
    from torch.distributed.checkpoint.state_dict import StateDictOptions, set_model_state_dict

    root.to_empty(device=device)
    full = {} if source is None else {PREFIX + name: t for name, t in source.state_dict().items()}
    set_model_state_dict(root, full, options=StateDictOptions(full_state_dict=True, broadcast_from_rank0=True))
    with torch.no_grad():
        for name, buffer in root.inner.named_buffers():
            if source is not None:
                buffer.copy_(source.get_buffer(name))
            dist.broadcast(buffer, src=0)


def _copy_shards(received: _Passes, root: _Passes, device: torch.device) -> None:
    """Fill `root`, sharded on the meta device like `received` (the same model class and config, on
    the same mesh), with `received`'s values: each rank copies its own shards and buffers, with no
    collective."""
    root.to_empty(device=device)
    with torch.no_grad():
        pairs = zip([*root.parameters(), *root.buffers()], [*received.parameters(), *received.buffers()], strict=True)
        for mine, theirs in pairs:
            mine.copy_(theirs)


class ShardedLearner(Learner):
    """One rank of a data-parallel, FSDP-sharded learner; see the module docstring."""

    flattens_parameters = False  # FSDP owns the storage of its sharded parameters

    def __init__(self, policy: torch.nn.Module, reference: torch.nn.Module, pad_id: int,
                 settings: LearnerSettings | None = None, version: int = 0, processor=None,
                 device: torch.device | str | None = None, source: torch.nn.Module | None = None):
        """`device`: where the shards live (default: the policy's); policy and reference may come on
        the CPU, and only their shards go to `device`. Or they come on the meta device (no weights),
        and `source`, a whole model on rank 0 only (None elsewhere), gives both their parameters
        and buffers, each rank receiving only its shards (`from_pretrained`)."""
        if not dist.is_initialized():
            raise RuntimeError("ShardedLearner needs an initialised torch.distributed process group")
        from torch.distributed.device_mesh import init_device_mesh

        self.rank, self.world = dist.get_rank(), dist.get_world_size()
        on_meta = next(policy.parameters()).is_meta
        if on_meta and (device is None or (source is None) != (self.rank != 0)):
            raise ValueError("models on the meta device need a `device`, and a `source` on rank 0 only")
        device = torch.device(device) if device is not None else next(policy.parameters()).device
        mesh = init_device_mesh(device.type, (self.world,))
        self._model_class, self._config = type(policy), policy.config
        owner = source if on_meta else policy  # whose generation config the checkpoint policy keeps
        self._generation_config = copy.deepcopy(getattr(owner, "generation_config", None))
        self._names = [name for name, _ in policy.named_parameters()]  # the optimiser's parameter order
        reference.eval().requires_grad_(False)
        dtype = (settings or LearnerSettings()).compute_dtype
        self._passes = {id(policy): shard(policy, mesh, dtype), id(reference): shard(reference, mesh, dtype)}
        if on_meta:  # rank 0's weights cross the group once: the reference's shards are the policy's
            _receive(self._passes[id(policy)], source, device)
            _copy_shards(self._passes[id(policy)], self._passes[id(reference)], device)
        super().__init__(policy, reference, pad_id, settings, version, processor)
        self._frame_params = [policy.get_parameter(name) for name in self._passes[id(policy)].frame_names]
        self._round = None  # (n groups, padding passes, padding batch, any frames) of the update in progress

    @classmethod
    def from_pretrained(cls, model_dir: str, pad_id: int, settings: LearnerSettings | None = None,
                        processor=None, device: torch.device | str = "cpu") -> "ShardedLearner":
        """Policy and reference from one HF-layout checkpoint dir (`learner.model.load_policy`'s),
        in host memory only once per group: rank 0 reads the weights, the other ranks only the
        config, and every rank builds both models on the meta device and receives its shards from
        rank 0. Rank 0 reads them in the dtype they are stored in where that is bfloat16 or float16
        throughout (`stored_dtype`): the float32 shards receive them tensor by tensor, upcast
        exactly, so its one copy of the model is half a float32 one. (Loading whole models on every
        rank takes two float32 copies of host memory per rank where the checkpoint is in another
        dtype, e.g. bfloat16; bench/bench_learner_sharded.py.)"""
        from transformers import AutoConfig, AutoModelForCausalLM, AutoModelForImageTextToText

        from learner.model import is_vlm_config, load_policy

        config = AutoConfig.from_pretrained(model_dir)
        auto = AutoModelForImageTextToText if is_vlm_config(config) else AutoModelForCausalLM
        with torch.device("meta"):
            policy, reference = (auto.from_config(config, dtype=torch.float32) for _ in range(2))
        source = load_policy(model_dir, stored_dtype(model_dir)) if dist.get_rank() == 0 else None
        return cls(policy, reference, pad_id, settings, processor=processor, device=device, source=source)

    def _logprobs(self, model: torch.nn.Module, batch):
        return self._passes[id(model)](batch)

    def _mine(self, groups: Sequence[TrainGroup]) -> list[TrainGroup]:
        start, stop = share_bounds(len(groups), self.world, self.rank)
        return list(groups[start:stop])

    def _padding(self, groups: Sequence[TrainGroup]) -> tuple[int, object]:
        """How many passes this rank adds to match the largest share, and the batch they run on."""
        largest = -(-len(groups) // self.world)
        missing = largest - len(self._mine(groups))
        return missing, (self._batch(groups[0]) if missing else None)

    @torch.no_grad()
    def _teacher_forced(self, model: torch.nn.Module, groups: Sequence[TrainGroup]) -> list[torch.Tensor]:
        out = super()._teacher_forced(model, self._mine(groups))
        missing, batch = self._padding(groups)
        for _ in range(missing):
            self._logprobs(model, batch)
        return out

    def _check(self, groups, old, ref) -> None:
        if groups:  # a rank with no share has nothing to check
            super()._check(groups, old, ref)
        elif (old is not None and len(old)) or len(ref):
            raise ValueError(f"this rank has no groups but was given {len(ref)} ref log-prob tensors")

    def update(self, groups: Sequence[TrainGroup], old: Sequence[torch.Tensor] | None,
               ref: Sequence[torch.Tensor]) -> dict[str, float]:
        """`old` and `ref`: this rank's share's, as its `old_logprobs` / `ref_logprobs` gave them."""
        if not groups:
            raise ValueError("update needs at least one group")
        self._round = (len(groups), *self._padding(groups), any(g.images for g in groups))
        try:
            metrics = super().update(self._mine(groups), old, ref)
        finally:
            self._round = None
        metrics["groups"] = float(len(groups))
        metrics["responses"] = float(sum(len(g.responses) for g in groups))
        return metrics

    def _step(self, prepared) -> dict:
        """One optimiser step of the whole group (module docstring: loss scale, padding, NaN guard)."""
        s = self.settings
        n_groups, missing, padding, frames = self._round
        self.optimizer.zero_grad(set_to_none=True)
        lr = self.optimizer.param_groups[0]["lr"]
        bad_inputs = bad_loss = False
        results = []  # (loss, stats) of this rank's groups with a finite loss
        for item in prepared:
            logp, mask, old, captured, finite = self._policy_pass(item)
            bad_inputs |= not finite
            loss, group_stats = policy_loss(logp, old, item[2], item[3], mask, s.clip_eps, s.beta)
            if torch.isfinite(loss):
                if captured:
                    item[1] = old
                results.append((float(loss.detach()), {k: float(v) for k, v in group_stats.items()}))
            else:
                bad_loss = True
            (loss * (self.world / n_groups)).backward()  # run even when bad: the collectives must match
        for _ in range(missing):
            logp, _mask = self._logprobs(self.policy, padding)
            (logp.sum() * 0.0).backward()
        if not frames:  # no group used the vision tower: no gradient (nor AdamW step, decay) for it
            for p in self._frame_params:
                p.grad = None
        flags = torch.tensor([float(bad_inputs), float(bad_loss)], device=self.device)
        dist.all_reduce(flags, op=dist.ReduceOp.MAX)
        if flags[0] > 0:
            return self._skip(lr, "inputs")
        if flags[1] > 0:
            return self._skip(lr, "loss")
        grad_norm = torch.nn.utils.clip_grad_norm_(self.params, s.max_grad_norm)
        grad_norm = grad_norm.full_tensor() if hasattr(grad_norm, "full_tensor") else grad_norm
        if not torch.isfinite(grad_norm):
            return self._skip(lr, "grad_norm")
        self.optimizer.step()
        self.scheduler.step()
        self.step += 1
        every = [None] * self.world
        dist.all_gather_object(every, results)  # rank order is mini-batch order (contiguous shares)
        results = [r for part in every for r in part]
        merged = merge_stats([{k: torch.tensor(v) for k, v in stats.items()} for _, stats in results])
        return {"skipped": False, "loss": sum(loss for loss, _ in results) / len(results),
                "grad_norm": float(grad_norm), "lr": lr, **{k: float(v) for k, v in merged.items()}}

    def _full_model_state(self) -> dict[str, torch.Tensor]:
        """The whole policy state dict on rank 0 (CPU, the model's own names), {} elsewhere."""
        from torch.distributed.checkpoint.state_dict import StateDictOptions, get_model_state_dict

        full = get_model_state_dict(self._passes[id(self.policy)],
                                    options=StateDictOptions(full_state_dict=True, cpu_offload=True))
        return {name.removeprefix(PREFIX): tensor for name, tensor in full.items()}

    def _tensor_state(self) -> tuple[dict, dict]:
        from torch.distributed.checkpoint.state_dict import StateDictOptions, get_optimizer_state_dict

        model = self._full_model_state()
        if not self.optimizer.state:  # before the first step: torch's getter would take a step at lr 0 to fill it
            return model, (copy.deepcopy(self.optimizer.state_dict()) if self.rank == 0 else {})
        full = get_optimizer_state_dict(self._passes[id(self.policy)], self.optimizer,
                                        options=StateDictOptions(full_state_dict=True, cpu_offload=True))
        if self.rank != 0:
            return {}, {}
        index = {PREFIX + name: i for i, name in enumerate(self._names)}
        optimizer = {"state": {index[name]: value for name, value in full["state"].items()},
                     "param_groups": [{**group, "params": [index[name] for name in group["params"]]}
                                      for group in full["param_groups"]]}
        return model, optimizer

    def _load_tensor_state(self, model: dict, optimizer: dict) -> None:
        from torch.distributed.checkpoint.state_dict import (StateDictOptions, set_model_state_dict,
                                                             set_optimizer_state_dict)

        root, options = self._passes[id(self.policy)], StateDictOptions(full_state_dict=True)
        set_model_state_dict(root, {PREFIX + name: tensor for name, tensor in model.items()}, options=options)
        if not optimizer["state"]:  # a state saved before the first step: nothing to shard (and torch's
            self.optimizer.load_state_dict(optimizer)  # setter would take a step at lr 0 to fill one)
            return
        names = [PREFIX + name for name in self._names]
        by_name = {"state": {names[int(i)]: value for i, value in optimizer["state"].items()},
                   "param_groups": [{**group, "params": [names[int(i)] for i in group["params"]]}
                                    for group in optimizer["param_groups"]]}
        # not strict: a parameter that never had a gradient (a VLM's vision tower before any frames)
        # has no AdamW state; torch's setter fills every missing one (a step at lr 0), so those go again
        set_optimizer_state_dict(root, self.optimizer, by_name,
                                 options=StateDictOptions(full_state_dict=True, strict=False))
        saved = {int(i) for i in optimizer["state"]}
        for i, p in enumerate(self.params):
            if i not in saved:
                self.optimizer.state.pop(p, None)

    def export_weights(self) -> dict[str, torch.Tensor]:
        """The whole policy under HF names, CPU, on rank 0 ({} elsewhere); a collective."""
        return {name: tensor.contiguous() for name, tensor in self._full_model_state().items()}

    def cpu_policy(self) -> torch.nn.Module | None:
        """An unsharded CPU copy of the policy on rank 0 (None elsewhere); a collective."""
        full = self._full_model_state()
        if self.rank != 0:
            return None
        with torch.device("meta"):  # no weights initialised only to be overwritten
            model = self._model_class(self._config)
        model.load_state_dict(full, assign=True)
        model.tie_weights()
        if self._generation_config is not None:  # the SFT checkpoint's (eos ids, sampling defaults), not the config's
            model.generation_config = copy.deepcopy(self._generation_config)
        for name, buffer in self.policy.named_buffers():  # FSDP shards parameters only: buffers are whole here
            owner, _, leaf = name.rpartition(".")
            model.get_submodule(owner)._buffers[leaf] = buffer.detach().to("cpu", copy=True)
        return model.eval()
