"""The learner: owns the trainable policy, the frozen reference, the optimiser; runs SPEC 6's update.

One iteration: `ref_logprobs(groups)` by teacher forcing (no grad), then `update(groups, old, ref)`
takes `updates_per_iteration` AdamW steps on the mini-batch, bumps the policy version once, and
returns metrics; `export_weights()` gives the engines the new weights. The old log-probs are
teacher-forced under pi_old too: either passed in (`old_logprobs(groups)`, a separate no-grad pass)
or, with `old=None`, taken from the first step's own forward pass, which runs under pi_old's
weights (no optimiser step has happened yet), so they are the same numbers without a second pass.
The loss is `learner.algos` (per-response token mean, group mean, mini-batch mean); gradients are
accumulated group by group, which equals the mini-batch mean's gradient with one group in memory.

Contracts and settled points:
- Both models stay in eval mode (no dropout), so the first step's log-probs equal pi_old's and
  rho = 1 exactly there (SPEC 6); the reference has requires_grad False and is never stepped.
- `old=None`: a group's old log-probs are captured (detached) at its first forward pass. A step
  that is skipped part-way (NaN guard) takes no optimiser step, so groups it did not reach are
  captured by the next step, still under pi_old.
- Learning rate: linear warm-up over `ceil(warmup_ratio * total_steps)` steps, the k-th step (0-based)
  at (k+1)/W of the peak, so no step runs at lr 0 (departure from HF's schedule, which starts at 0);
  then constant or cosine decay to 0 at `total_steps`.
- NaN/inf guard: a step whose inputs (old/ref log-probs on response tokens, advantages), loss or
  gradient norm are not finite is skipped: gradients zeroed, no
  optimiser or scheduler step, counted in `steps_skipped`. The weights stay as they were.
- A group carries the policy version of its rollouts; `update` refuses one from another version.
- A text group's passes (reference, old, update) all run its prompt once and the responses on its
  repeated KV cache (`learner.model.group_logprobs`): P + G*T positions instead of G*(P + T). One
  path for all three keeps the explicit old log-probs equal to the update's own pass, and the
  reference's equal to the policy's while the two weights are equal, bit for bit. A policy whose
  RoPE is rescaled by each call's length (`learner.model.shares_prompts`) runs padded rows instead.
- A VLM policy's groups carry their frames; its learner holds the processor and teacher-forces with
  the frames (`collate_vlm_group`), so old, reference and new log-probs condition on what the engine
  saw. Its passes too run the prompt once, frames included: the vision tower encodes a group's frames
  once per pass, not once per response. The batches of the reference (or old) pass are kept for the
  update over the same groups, so the frames are opened and processed once per iteration.
- `state()` holds model, optimiser, scheduler, step, version and the torch, CUDA, python and numpy
  RNG states; the reference is not in it (it is the SFT policy, rebuilt from its source on resume).
- Device: the learner computes where its policy lives (`qsgrpo.local.build_learner` places policy
  and reference by `optim.device`); every batch goes there. What it returns for others to keep or
  send, `state()`, `cpu_policy()` and `export_weights()`, is on the CPU, so a driver without a GPU
  can hold it; log-probs stay on the learner's device (they come back to it in `update`), and a GPU
  learner returns them once its kernels have finished, so the loop's phase timers split truly.
- The policy's parameters live in one buffer per dtype (`learner.flat.flatten_parameters_`, at
  construction, before the optimiser), so the weights it exports travel in few buffers; values,
  shapes, strides and alignment are the parameters' own, and so is every number the learner computes.
The learner knows nothing about engines, buffers, search or rewards beyond the numbers in a group.
"""
from __future__ import annotations

import contextlib
import copy
import math
import random
from dataclasses import dataclass
from typing import Literal, Sequence

import numpy as np
import torch

from learner.algos import group_advantages, merge_stats, policy_loss
from learner.flat import flatten_parameters_
from learner.model import (Batch, GroupBatch, collate, collate_group, collate_vlm, collate_vlm_group,
                           continuation_logprobs, group_logprobs, shares_prompts, state_dict_for_engine)


class StaleGroupError(ValueError):
    """A group's rollouts came from a policy version other than the learner's pi_old."""


@dataclass
class TrainGroup:
    """One sample's group: G responses to one prompt with their rewards.

    `version`: the policy version that produced the rollouts' old log-probs (None: not checked).
    `images`: the prompt's frames, one image placeholder each in `prompt_ids` (a VLM policy's; the
    learner feeds them through its processor, as the engine did when it sampled).
    """

    prompt_ids: list[int]
    responses: list[list[int]]
    rewards: list[float]
    version: int | None = None
    images: tuple[str, ...] = ()

    def __post_init__(self):
        if not self.prompt_ids:
            raise ValueError("prompt_ids must not be empty")
        if not self.responses or len(self.responses) != len(self.rewards):
            raise ValueError(f"{len(self.responses)} responses but {len(self.rewards)} rewards")
        if any(len(r) == 0 for r in self.responses):
            raise ValueError("every response needs at least one token")


def pass_precision(compute_dtype: str, device: torch.device):
    """The context a teacher-forced pass runs in: nothing for float32, bfloat16 autocast otherwise
    (the weights and AdamW stay float32)."""
    if compute_dtype == "float32":
        return contextlib.nullcontext()
    return torch.autocast(device.type, dtype=torch.bfloat16)


@dataclass
class LearnerSettings:
    """Optimiser and loss settings (names as in qsgrpo.config.OptimConfig)."""

    lr: float = 1e-6
    warmup_ratio: float = 0.03
    schedule: Literal["constant", "cosine"] = "constant"
    total_steps: int = 1000  # optimiser steps of the whole job: iterations * updates_per_iteration
    max_grad_norm: float = 1.0
    weight_decay: float = 0.0
    betas: tuple[float, float] = (0.9, 0.999)
    updates_per_iteration: int = 1
    clip_eps: float = 0.2
    beta: float = 0.001
    adv_eps: float = 1e-4
    compute_dtype: Literal["float32", "bfloat16"] = "float32"  # of the passes; weights and AdamW stay float32

    def __post_init__(self):
        if self.compute_dtype not in ("float32", "bfloat16"):
            raise ValueError(f"compute_dtype must be 'float32' or 'bfloat16', got {self.compute_dtype!r}")
        if self.schedule not in ("constant", "cosine"):
            raise ValueError(f"schedule must be 'constant' or 'cosine', got {self.schedule!r}")
        if self.total_steps < 1 or self.updates_per_iteration < 1 or not 0 <= self.warmup_ratio <= 1:
            raise ValueError("need total_steps >= 1, updates_per_iteration >= 1, 0 <= warmup_ratio <= 1")


class LRSchedule:
    """Multiplier of the peak lr for the k-th optimiser step (a LambdaLR lambda; picklable)."""

    def __init__(self, warmup_ratio: float, total_steps: int, schedule: str):
        self.warmup = math.ceil(warmup_ratio * total_steps)
        self.total = total_steps
        self.schedule = schedule

    def __call__(self, k: int) -> float:
        if k < self.warmup:
            return (k + 1) / self.warmup
        if self.schedule == "constant":
            return 1.0
        progress = min(1.0, (k - self.warmup) / max(1, self.total - self.warmup))
        return 0.5 * (1.0 + math.cos(math.pi * progress))


class Learner:
    """Policy, frozen reference, AdamW + schedule; see the module docstring for the contracts."""

    flattens_parameters = True  # `learner.flat`; a sharded learner's parameters are FSDP's own

    def __init__(self, policy: torch.nn.Module, reference: torch.nn.Module, pad_id: int,
                 settings: LearnerSettings | None = None, version: int = 0, processor=None):
        """`processor`: a VLM policy's processor (`learner.model.vlm_processor`), None for a text policy."""
        self.settings = s = settings or LearnerSettings()
        self.processor = processor
        self.policy = policy.eval().requires_grad_(True)
        self.reference = reference.eval().requires_grad_(False)
        self.pad_id = pad_id
        self.share_prompts = shares_prompts(policy.config)  # else every pass runs the padded rows
        self.device = next(policy.parameters()).device
        reference_device = next(reference.parameters()).device
        if reference_device != self.device:
            raise ValueError(f"the reference is on {reference_device}, the policy on {self.device}")
        if self.flattens_parameters:
            flatten_parameters_(self.policy)  # one buffer per dtype for the weight push (module docstring)
        self.params = [p for p in self.policy.parameters()]
        self.optimizer = torch.optim.AdamW(self.params, lr=s.lr, betas=s.betas, weight_decay=s.weight_decay)
        self.scheduler = torch.optim.lr_scheduler.LambdaLR(
            self.optimizer, LRSchedule(s.warmup_ratio, s.total_steps, s.schedule))
        self.step = 0  # optimiser steps taken
        self.version = version  # policy version: +1 per update() call
        self.steps_skipped = 0  # non-finite steps skipped over the learner's life
        self._kept = None  # (content keys, batches) of the last no-grad pass (`_batches`)

    def _batch(self, group: TrainGroup) -> Batch | GroupBatch:
        """A group as one prompt (with a VLM's frames) and its responses, `group_logprobs` running
        the prompt once; as padded prompt+response rows where the RoPE forbids it."""
        prefixes = [group.prompt_ids] * len(group.responses)
        if group.images and self.processor is None:
            raise ValueError("a group carries frames but the policy is text-only (no processor)")
        if self.processor is not None and self.share_prompts:
            batch = collate_vlm_group(self.processor, group.prompt_ids, group.responses, group.images, self.pad_id)
        elif self.processor is not None:
            frames = [list(group.images)] * len(group.responses)
            batch = collate_vlm(self.processor, prefixes, group.responses, frames, self.pad_id)
        elif self.share_prompts:
            batch = collate_group(group.prompt_ids, group.responses, self.pad_id)
        else:
            batch = collate(prefixes, group.responses, self.pad_id)
        return batch.to(self.device)

    def _logprobs(self, model: torch.nn.Module, batch: Batch | GroupBatch) -> tuple[torch.Tensor, torch.Tensor]:
        """One teacher-forced pass, in `compute_dtype` (`pass_precision`; the log-softmax is float32)."""
        with pass_precision(self.settings.compute_dtype, self.device):
            return teacher_forced_pass(model, batch)

    def _batches(self, groups: Sequence[TrainGroup], keep: bool) -> list[Batch | GroupBatch]:
        """Each group's `_batch`, reused from the last call if that was over the same groups (by
        content: Ray sends them to each call anew), so a VLM group's frames are opened and processed
        once per iteration, not once per pass. `keep`: hold them for the next call (the no-grad
        passes); `update` takes them and holds nothing after it."""
        keys = [(tuple(g.prompt_ids), tuple(map(tuple, g.responses)), tuple(g.images)) for g in groups]
        kept, self._kept = self._kept, None
        batches = kept[1] if kept is not None and kept[0] == keys else [self._batch(g) for g in groups]
        if keep:
            self._kept = (keys, batches)
        return batches

    @torch.no_grad()
    def _teacher_forced(self, model: torch.nn.Module, groups: Sequence[TrainGroup]) -> list[torch.Tensor]:
        """Returns once the values exist: on a GPU the kernels are waited for, so the time of this
        pass is counted here and not in whatever reads the tensors next (the loop's phase timers)."""
        out = [self._logprobs(model, batch)[0] for batch in self._batches(groups, keep=True)]
        if self.device.type == "cuda":
            torch.cuda.synchronize(self.device)
        return out

    def old_logprobs(self, groups: Sequence[TrainGroup]) -> list[torch.Tensor]:
        """Per group (G, T) token log-probs under the current policy (pi_old before update)."""
        return self._teacher_forced(self.policy, groups)

    def ref_logprobs(self, groups: Sequence[TrainGroup]) -> list[torch.Tensor]:
        """Per group (G, T) token log-probs under the frozen reference policy."""
        return self._teacher_forced(self.reference, groups)

    def _check(self, groups, old, ref) -> None:
        n_old = len(groups) if old is None else len(old)
        if not groups or n_old != len(groups) or len(ref) != len(groups):
            raise ValueError(f"{len(groups)} groups, {n_old} old and {len(ref)} ref log-prob tensors")
        for i, g in enumerate(groups):
            if g.version is not None and g.version != self.version:
                raise StaleGroupError(f"group {i} is from version {g.version}, learner holds {self.version}")
            shape = (len(g.responses), max(len(r) for r in g.responses))
            if (old is not None and tuple(old[i].shape) != shape) or tuple(ref[i].shape) != shape:
                raise ValueError(f"group {i}: expected log-probs of shape {shape}")

    def update(self, groups: Sequence[TrainGroup], old: Sequence[torch.Tensor] | None,
               ref: Sequence[torch.Tensor]) -> dict[str, float]:
        """`updates_per_iteration` steps on the mini-batch, then version += 1. Returns metrics.
        `old=None`: old log-probs from the first step's forward pass (module docstring)."""
        self._check(groups, old, ref)
        s = self.settings
        prepared = [
            [batch, None if old is None else old[i].to(self.device), ref[i].to(self.device),
             group_advantages(torch.tensor(g.rewards, dtype=torch.float32, device=self.device), s.adv_eps)]
            for i, (g, batch) in enumerate(zip(groups, self._batches(groups, keep=False)))
        ]
        steps = [self._step(prepared) for _ in range(s.updates_per_iteration)]
        self.version += 1
        return self._summary(steps, groups)

    def _step(self, prepared) -> dict:
        """One optimiser step over all groups (gradient accumulated group by group)."""
        s = self.settings
        self.optimizer.zero_grad(set_to_none=True)
        lr = self.optimizer.param_groups[0]["lr"]
        losses, stats = [], []
        for item in prepared:
            logp, mask, old, captured, finite = self._policy_pass(item)
            if not finite:
                return self._skip(lr, "inputs")
            loss, group_stats = policy_loss(logp, old, item[2], item[3], mask, s.clip_eps, s.beta)
            if not torch.isfinite(loss):  # a non-finite forward pass lands here, captured or not
                return self._skip(lr, "loss")
            if captured:
                item[1] = old
            (loss / len(prepared)).backward()
            losses.append(loss.detach())
            stats.append(group_stats)
        grad_norm = torch.nn.utils.clip_grad_norm_(self.params, s.max_grad_norm)
        if not torch.isfinite(grad_norm):
            return self._skip(lr, "grad_norm")
        self.optimizer.step()
        self.scheduler.step()
        self.step += 1
        merged = {k: float(v) for k, v in merge_stats(stats).items()}
        return {"skipped": False, "loss": float(torch.stack(losses).mean()),
                "grad_norm": float(grad_norm), "lr": lr, **merged}

    def _policy_pass(self, item) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, bool, bool]:
        """The policy's pass over one prepared group [batch, old, ref, advantages]: (log-probs, mask,
        old log-probs, whether they were captured from this pass, whether the inputs are finite)."""
        batch, old, ref, adv = item
        logp, mask = self._logprobs(self.policy, batch)
        captured = old is None
        if captured:  # no optimiser step yet: this forward pass runs under pi_old
            old = logp.detach()
        # a non-finite old/ref log-prob or advantage can leave the loss finite (a clipped or
        # zero-weighted term) and still say nothing true: the step is skipped, not taken.
        finite = ((captured or torch.isfinite(old[mask]).all()) and torch.isfinite(ref[mask]).all()
                  and torch.isfinite(adv).all())
        return logp, mask, old, captured, bool(finite)

    def _skip(self, lr: float, reason: str) -> dict:
        """The NaN/inf guard: drop this step's gradients, leave weights and schedule untouched."""
        self.optimizer.zero_grad(set_to_none=True)
        self.steps_skipped += 1
        return {"skipped": True, "reason": reason, "lr": lr}

    def _summary(self, steps: list[dict], groups: Sequence[TrainGroup]) -> dict[str, float]:
        taken = [m for m in steps if not m["skipped"]]
        out = {
            "version": float(self.version), "step": float(self.step), "lr": steps[-1]["lr"],
            "steps_taken": float(len(taken)), "steps_skipped": float(len(steps) - len(taken)),
            "skipped_nonfinite_loss": float(sum(m.get("reason") == "loss" for m in steps)),
            "skipped_nonfinite_grad": float(sum(m.get("reason") == "grad_norm" for m in steps)),
            "skipped_nonfinite_inputs": float(sum(m.get("reason") == "inputs" for m in steps)),
            "groups": float(len(groups)), "responses": float(sum(len(g.responses) for g in groups)),
        }
        if taken:
            for key in ("loss", "grad_norm", "kl_mean", "clip_frac", "ratio_mean", "surrogate_mean"):
                out[key] = sum(m[key] for m in taken) / len(taken)
            out["ratio_max"] = max(m["ratio_max"] for m in taken)
            out["ratio_min"] = min(m["ratio_min"] for m in taken)
            out["tokens"] = taken[0]["tokens"]
            first = steps[0]
            if not first["skipped"]:  # |rho - 1| on the first step: 0 when old log-probs are pi_old's
                out["first_step_ratio_dev"] = max(first["ratio_max"] - 1.0, 1.0 - first["ratio_min"])
        return out

    def export_weights(self) -> dict[str, torch.Tensor]:
        """A snapshot of the policy under HF names for the engines (later steps do not change it), in
        CPU memory: never a second copy of the weights on a GPU that an engine may share."""
        return _cpu_copy(state_dict_for_engine(self.policy))

    def cpu_policy(self) -> torch.nn.Module:
        """A copy of the policy as a CPU module (`module_copy`; to save or send where there is no GPU)
        that later steps do not change, each tensor with a storage of its own: pickled, a view of
        the flat parameters' buffer would carry the whole buffer with it, once per parameter."""
        return module_copy(self.policy, "cpu")

    def state(self) -> dict:
        """Everything to resume exactly (a snapshot of CPU tensors, whatever the learner's device;
        safe for `torch.save`, weights_only loads; `load_state` puts them back on the device)."""
        model, optimizer = self._tensor_state()
        return {
            "model": model,
            "optimizer": optimizer,
            "scheduler": copy.deepcopy(self.scheduler.state_dict()),
            "step": self.step,
            "version": self.version,
            "steps_skipped": self.steps_skipped,
            "rng": {
                "torch": torch.get_rng_state(),
                "cuda": torch.cuda.get_rng_state_all() if torch.cuda.is_available() else [],
                "python": random.getstate(),
                "numpy": _numpy_rng_state(),
            },
        }

    def load_state(self, state: dict) -> None:
        """Restore what `state()` saved into this learner (same model architecture and settings, but
        for `total_steps`: the saved step count continues on this learner's schedule, so a run
        extended to more iterations keeps decaying to its new end instead of sitting at lr 0). The
        warm-up keeps the saved run's length: recomputed from the longer total, a run already past
        its warm-up would go back into it (10 -> 1000 iterations at step 5: lr x0.2)."""
        self._load_tensor_state(state["model"], state["optimizer"])
        self.scheduler.load_state_dict(state["scheduler"])  # also overwrites the LRSchedule's fields
        saved = self.scheduler.lr_lambdas[0]
        s = self.settings
        schedule = LRSchedule(s.warmup_ratio, s.total_steps, s.schedule)
        schedule.warmup = saved.warmup
        self.scheduler.lr_lambdas = [schedule]
        for group, base in zip(self.optimizer.param_groups, self.scheduler.base_lrs):
            group["lr"] = base * schedule(self.scheduler.last_epoch)
        self.step = int(state["step"])
        self.version = int(state["version"])
        self.steps_skipped = int(state["steps_skipped"])
        rng = state["rng"]
        torch.set_rng_state(rng["torch"])
        if torch.cuda.is_available():  # the GPUs both processes see: a resume may see fewer or more
            for index, generator in enumerate(rng["cuda"][:torch.cuda.device_count()]):
                torch.cuda.set_rng_state(generator, index)
        random.setstate(_as_python_rng_state(rng["python"]))
        if "numpy" in rng:  # checkpoints written before 2026-12-24 hold none
            _set_numpy_rng_state(rng["numpy"])

    def _tensor_state(self) -> tuple[dict, dict]:
        """CPU copies of the model's and the optimiser's state dicts (the optimiser's keyed by
        parameter index, torch's own format)."""
        return _cpu_copy(self.policy.state_dict()), _cpu_copy(self.optimizer.state_dict())

    def _load_tensor_state(self, model: dict, optimizer: dict) -> None:
        self.policy.load_state_dict(model)
        self.optimizer.load_state_dict(optimizer)


def teacher_forced_pass(model: torch.nn.Module, batch: Batch | GroupBatch) -> tuple[torch.Tensor, torch.Tensor]:
    """(log-probs (B, T), mask) of a batch: a group's prompt once (`GroupBatch`) or padded rows."""
    if isinstance(batch, GroupBatch):
        return group_logprobs(model, batch)
    return continuation_logprobs(model, batch)


def module_copy(model: torch.nn.Module, device: torch.device | str) -> torch.nn.Module:
    """A deep copy of `model` with its parameters, buffers and other tensor attributes on `device`,
    each copied there straight from the original (never a second copy on the original's device,
    which a GPU may not hold); tied tensors stay tied and `requires_grad` stays as it was."""
    tensors = [*model.parameters(), *model.buffers()]
    tensors += [v for m in model.modules() for v in vars(m).values() if isinstance(v, torch.Tensor)]
    memo = {}
    for tensor in tensors:
        if id(tensor) not in memo:
            moved = tensor.detach().to(device, copy=True)
            memo[id(tensor)] = (torch.nn.Parameter(moved, requires_grad=tensor.requires_grad)
                                if isinstance(tensor, torch.nn.Parameter) else moved)
    return copy.deepcopy(model, memo)


def _cpu_copy(value):
    """A deep copy of a state dict's nested dicts, lists and tuples with every tensor a CPU copy."""
    if isinstance(value, torch.Tensor):
        return value.detach().to("cpu", copy=True)
    if isinstance(value, dict):
        return {k: _cpu_copy(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return type(value)(_cpu_copy(v) for v in value)
    return copy.deepcopy(value)


def _numpy_rng_state() -> dict:
    """numpy's global generator as weights_only-loadable data. vLLM's GPU model runner (V2) gives a
    request without a seed one drawn from it (`vllm/v1/worker/gpu/sample/states.py`), so an
    in-process engine's sampling continues exactly on resume only if this stream does too."""
    name, keys, pos, has_gauss, cached = np.random.get_state()
    return {"name": str(name), "keys": torch.from_numpy(keys.astype(np.int64)), "pos": int(pos),
            "has_gauss": int(has_gauss), "cached_gaussian": float(cached)}


def _set_numpy_rng_state(state: dict) -> None:
    np.random.set_state((state["name"], state["keys"].numpy().astype(np.uint32), state["pos"],
                         state["has_gauss"], state["cached_gaussian"]))


def _as_python_rng_state(state) -> tuple:
    """random.setstate needs tuples; a state that went through torch.save/load may hold lists."""
    version, internal, gauss = state
    return (version, tuple(internal), gauss)
