"""`probe_variants.py RUN PROBE_DATASET`: the probe's ridge on a run's features, four ways (filter with
posterior modes or samples; read z as the one-hot or as E[z]), scored on the 4 episodes the old
seeded split held out, then with all 40 scored by 5-fold cross-validation over episodes."""

import glob
import sys
from pathlib import Path

import numpy as np
import torch

from mvd_pipeline.data.cache import EpisodeCache
from mvd_pipeline.runs import probe as P
from mvd_pipeline.runs.checkpoint import agent_from_checkpoint, load_checkpoint

torch.set_num_threads(1)
torch.manual_seed(0)
run, dataset = sys.argv[1], Path(sys.argv[2])
agent = agent_from_checkpoint(load_checkpoint(sorted(glob.glob(run + "/checkpoints/step-*"))[-1]))
agent.eval()
wm = agent.world_model
views = ["blind_right", "blind_left"]
cache = EpisodeCache.load_or_build(dataset, views=views, image_size=64)
n = 40
score = [4, 11, 24, 27]  # the old seeded split's held-out episodes
fit = [e for e in range(n) if e not in score]
states = P.read_states(dataset, range(n))
groups = P.task_state_groups("reacher_blind", states[0].shape[1])
masks = {"all": None, "R": torch.tensor([True, False]), "L": torch.tensor([False, True])}
feats = {}
for ep in range(n):
    d = cache.episode(ep)
    images = torch.from_numpy(np.asarray(d["images"]))[None]
    action = torch.from_numpy(np.asarray(d["action"], np.float32))[None]
    prev = torch.zeros_like(action)
    prev[:, 1:] = action[:, :-1]
    t = action.shape[1]
    is_first = torch.zeros(1, t, dtype=torch.bool)
    is_first[:, 0] = True
    with torch.no_grad():
        x = wm.encoder_input(images.reshape(-1, *images.shape[2:]), None)
        embed = wm.encoder(x).float().reshape(1, t, 2, -1)
        for name, m in masks.items():
            mask = None if m is None else m.expand(1, t, 2)
            for filt in ("mode", "sample"):
                h, z, post, _ = wm.rssm.observe(embed, prev, is_first, mask, sample=(filt == "sample"))
                for read, zz in (("z", z), ("Ez", wm.rssm.latent.expectation(post))):
                    feats.setdefault((name, filt, read), []).append(torch.cat([h, zz], -1)[0].numpy())


def show(key, r2):
    cells = "  ".join(f"{k} {v:+.2f}" for k, v in r2.items())
    print(f"{key[0]:3s} filter={key[1]:6s} z={key[2]:2s}  {cells}  mean {P.mean_r2(r2):+.2f}")


print(run, "\nscored on the 4 held-out episodes")
for key, f in feats.items():
    fit_x, score_x = [f[e] for e in fit], [f[e] for e in score]
    show(key, P.fit_and_score(fit_x, [states[e] for e in fit], score_x, [states[e] for e in score], groups)[0])
print("5-fold cross-validation over all 40 episodes (every target scored once)")
for key, f in feats.items():
    if key[2] == "z":
        show(key, P.cross_validated_r2(f, [states[e] for e in range(n)], groups, folds=5))
