"""Where an update's time goes, by phase of the method: `profile_update(learner, batch)`.

The phases are the parts of the method (encoder passes, crops, the posterior/prior scan, fusion, KL,
reward head, NCE and overshooting, probe decoder, imagination, actor and critic losses, gradient
clipping, optimiser steps), each with its forward and its backward time. A phase is a
`torch.profiler.record_function` scope put around the part while profiling only (the model's code
carries no profiling calls). A backward kernel belongs to the phase whose forward op made its graph
node: the profiler tags both with the same autograd sequence number. What no phase claims is
"other": Python glue, the autograd engine's own bookkeeping and small ops between phases.

torch.profiler itself slows many small ops, so the shares are what to read; `time_updates` gives the
unprofiled seconds per update. `update_flops` counts the matrix products and convolutions of one
update (torch.utils.flop_counter, forward and backward) and `matmul_rate` the machine's large-matmul
speed: their ratio is the fastest this update could run in fp32 on this CPU.
"""

from __future__ import annotations

import contextlib
import functools
import time
from collections import defaultdict
from dataclasses import dataclass

import torch
from torch.profiler import ProfilerActivity, profile, record_function
from torch.utils.flop_counter import FlopCounterMode

from mvd_pipeline.models import Learner
from mvd_pipeline.models import behavior as behavior_module
from mvd_pipeline.models import world_model as world_model_module

PREFIX = "phase:"
BACKWARD = "backward (engine)"
OTHER = "other (glue, small ops)"


@dataclass
class PhaseRow:
    phase: str
    forward_ms: float
    backward_ms: float

    @property
    def total_ms(self) -> float:
        return self.forward_ms + self.backward_ms


@dataclass
class UpdateProfile:
    rows: list[PhaseRow]  # by phase, largest first; `other` and the engine last
    ops: list[tuple[str, float]]  # (op name, self CPU ms per update), largest first
    profiled_ms: float  # one profiled update, wall-clock

    def table(self) -> str:
        total = sum(r.total_ms for r in self.rows) or 1.0
        lines = [f"{'phase':<34} {'fwd ms':>8} {'bwd ms':>8} {'total ms':>9} {'share':>6}"]
        for r in self.rows:
            lines.append(
                f"{r.phase:<34} {r.forward_ms:>8.1f} {r.backward_ms:>8.1f} {r.total_ms:>9.1f}"
                f" {r.total_ms / total:>6.1%}"
            )
        lines.append(f"{'profiled update':<34} {'':>8} {'':>8} {self.profiled_ms:>9.1f}")
        return "\n".join(lines)

    def op_table(self, top: int = 12) -> str:
        total = sum(ms for _, ms in self.ops) or 1.0
        lines = [f"{'op (self CPU time)':<52} {'ms':>8} {'share':>6}"]
        lines += [f"{name[:52]:<52} {ms:>8.1f} {ms / total:>6.1%}" for name, ms in self.ops[:top]]
        return "\n".join(lines)


def _scoped(label: str, fn):
    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        with record_function(PREFIX + label):
            return fn(*args, **kwargs)

    return wrapper


@contextlib.contextmanager
def phases(learner: Learner):
    """Puts a profiler scope around each phase of `learner`'s update; undone on exit."""
    agent = learner.agent
    wm, behavior = agent.world_model, agent.behavior
    patches: list[tuple[object, str, str]] = [
        (wm.encoder, "forward", "encoder"),
        (world_model_module, "random_shift", "crops"),
        (wm, "encoder_input", "images to float"),
        (wm.rssm, "observe", "posterior/prior scan"),
        (wm.rssm.latent, "fuse", "fusion (PoE)"),
        (wm.rssm.latent, "kl_loss", "KL"),
        (wm, "reward_ensemble", "reward head"),
        (wm.decoder, "forward", "decoder"),
        (behavior, "imagine", "imagination (prior + actor)"),
        (behavior.critic, "forward", "critic"),
        (behavior.target_critic, "forward", "target critic"),
        (behavior_module, "lambda_return", "lambda-returns"),
        (behavior, "update_target", "target update"),
        (torch.nn.utils, "clip_grad_norm_", "gradient clipping"),
        (torch.Tensor, "backward", BACKWARD),
    ]
    if wm.contrastive_head is not None:
        patches.append((wm.contrastive_head, "project", "NCE + overshooting"))
        patches.append((wm.contrastive_head, "score", "NCE + overshooting"))
    patches += [(optimizer, "step", "optimiser steps") for optimizer in learner.optimizers.values()]
    saved = []
    for owner, attr, label in patches:
        # An instance's patch shadows its class's method and is deleted after; a module or class
        # attribute of its own is put back.
        own = attr in vars(owner)
        saved.append((owner, attr, own, getattr(owner, attr)))
        setattr(owner, attr, _scoped(label, getattr(owner, attr)))
    try:
        yield
    finally:
        for owner, attr, own, original in reversed(saved):
            if own:
                setattr(owner, attr, original)
            else:
                delattr(owner, attr)


def profile_update(learner: Learner, batch: dict, updates: int = 2) -> UpdateProfile:
    """Profile `updates` learner updates on `batch` (after one warm-up) and attribute their time."""
    learner.update(batch)  # warm-up: allocator, oneDNN primitives
    with phases(learner), profile(activities=[ProfilerActivity.CPU]) as prof:
        start = time.perf_counter()
        for _ in range(updates):
            with record_function(PREFIX + OTHER):
                learner.update(batch)
        profiled_ms = 1e3 * (time.perf_counter() - start) / updates
    events = [e for e in prof.events() if not e.is_async]
    forward: dict[str, float] = defaultdict(float)
    backward: dict[str, float] = defaultdict(float)

    def phase_of(event) -> str | None:
        parent = event.cpu_parent
        while parent is not None and not parent.name.startswith(PREFIX):
            parent = parent.cpu_parent
        return None if parent is None else parent.name[len(PREFIX) :]

    # The phase of the forward op that made each graph node, by (thread, sequence number). Every op
    # records the number the next node will take, so ops that make no node (a `.to`, a composite's
    # outer call) share it with the op after them: the node's maker is the last of them to start.
    made_by: dict[tuple[int, int], tuple[int, str]] = {}
    for e in events:
        if e.sequence_nr >= 0 and not e.name.startswith("autograd::engine") and not e.name.startswith(PREFIX):
            phase = phase_of(e)
            key = (e.thread, e.sequence_nr)
            if phase is not None and phase != BACKWARD and e.time_range.start >= made_by.get(key, (-1, ""))[0]:
                made_by[key] = (e.time_range.start, phase)
    for e in events:
        duration = e.time_range.elapsed_us() / 1e3
        if e.name.startswith(PREFIX):
            label = e.name[len(PREFIX) :]
            forward[label] += duration
            parent = phase_of(e)
            if parent is not None:
                forward[parent] -= duration  # a phase's time is its own, not its sub-phases'
        elif e.name.startswith("autograd::engine::evaluate_function"):
            owner = made_by.get((e.fwd_thread if e.fwd_thread is not None else e.thread, e.sequence_nr), (0, None))[1]
            parent = phase_of(e)
            if owner is not None:
                backward[owner] += duration
                if parent is not None:
                    forward[parent] -= duration  # not the engine's (or glue's) own time
    labels = set(forward) | set(backward)
    rows = [PhaseRow(label, forward[label] / updates, backward[label] / updates) for label in labels]
    last = {BACKWARD: 1, OTHER: 2}
    rows.sort(key=lambda r: (last.get(r.phase, 0), -r.total_ms))
    ops = defaultdict(float)
    for average in prof.key_averages():
        if not average.key.startswith(PREFIX):
            ops[average.key] += average.self_cpu_time_total / 1e3 / updates
    return UpdateProfile(rows, sorted(ops.items(), key=lambda kv: -kv[1]), profiled_ms)


def time_updates(learner: Learner, batch: dict, updates: int = 3) -> tuple[float, float]:
    """(best, median) wall-clock seconds of one update on `batch`, after one warm-up update."""
    learner.update(batch)
    times = []
    for _ in range(updates):
        start = time.perf_counter()
        learner.update(batch)
        times.append(time.perf_counter() - start)
    times.sort()
    return times[0], times[len(times) // 2]


def update_flops(learner: Learner, batch: dict) -> float:
    """Floating-point operations of the matrix products and convolutions of one update."""
    with FlopCounterMode(display=False) as counter:
        learner.update(batch)
    return float(counter.get_total_flops())


def matmul_rate(size: int = 2048, repeats: int = 5) -> float:
    """FLOP/s of one large fp32 matrix product on this machine (the best of `repeats`)."""
    a, b = torch.randn(size, size), torch.randn(size, size)
    a @ b
    best = float("inf")
    for _ in range(repeats):
        start = time.perf_counter()
        a @ b
        best = min(best, time.perf_counter() - start)
    return 2 * size**3 / best
