"""The learner's schedule and its memory: the picture decoder's every-n-th update, freed memory kept."""

from __future__ import annotations

import dataclasses
import subprocess
import sys

import torch
from helpers_models import random_batch, tiny_config

from mvd_pipeline.models import Learner, build_agent


def test_the_picture_decoder_trains_on_every_nth_update_and_the_model_on_every_one():
    config = tiny_config()
    config = dataclasses.replace(config, world_model=dataclasses.replace(config.world_model, probe_decoder_every=3))
    torch.manual_seed(0)
    learner = Learner(build_agent("mvdreamingv2", 2, 2, 16, config))
    decoder, encoder = learner.agent.world_model.decoder, learner.agent.world_model.encoder
    changed = []
    for step in range(6):
        before = [p.detach().clone() for p in (*decoder.parameters(), *encoder.parameters())]
        metrics = learner.update(random_batch(seed=step))
        after = [*decoder.parameters(), *encoder.parameters()]
        moved = [not torch.equal(b, a) for b, a in zip(before, after)]
        n = len(list(decoder.parameters()))
        changed.append(any(moved[:n]))
        assert all(moved[n:]), "the model itself trains on every update"
        assert ("decoder_loss" in metrics) == changed[-1]
    assert changed == [True, False, False, True, False, False]


def test_freed_activations_are_reused_without_faulting_their_pages_in_again():
    # In fresh processes, with the setting and without: a 96 MB block (above glibc's largest mmap
    # threshold, 32 MB) allocated, touched and freed again and again, as an update's activations are.
    # Without it every allocation faults all its pages in; with it, glibc keeps the freed pages (on this
    # machine every other allocation, at least, gets them back untouched).
    script = """
import resource, sys, torch
from mvd_pipeline.models.memory import keep_freed_memory
if sys.argv[1] == "keep":
    assert keep_freed_memory()
size = 32 * 2**20 // 4 * 3
block = torch.ones(size)  # the first allocation faults its pages in either way
del block
faults = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
for _ in range(6):
    block = torch.ones(size)
    del block
print(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - faults)
"""

    def refaults(mode: str) -> int:
        run = subprocess.run([sys.executable, "-c", script, mode], capture_output=True, text=True, check=True)
        return int(run.stdout)

    kept, fresh = refaults("keep"), refaults("default")
    assert fresh > 6 * 20_000  # the control: every allocation faults its ~24k pages
    assert kept < 0.6 * fresh, (kept, fresh)
