"""Probe the fused state four ways: filter with posterior modes or samples; read z as the one-hot or as E[z]."""
import sys, glob, numpy as np, torch
from pathlib import Path
from mvd_pipeline.runs.checkpoint import load_checkpoint, agent_from_checkpoint
from mvd_pipeline.data.cache import EpisodeCache
from mvd_pipeline.runs import probe as P
torch.set_num_threads(1); torch.manual_seed(0)
run = sys.argv[1]; ds = Path("/work/exp/ds/b/probe")
agent = agent_from_checkpoint(load_checkpoint(sorted(glob.glob(run + "/checkpoints/step-*"))[-1])); agent.eval()
wm = agent.world_model; lat = wm.rssm.latent
views = ["blind_right", "blind_left"]
cache = EpisodeCache.load_or_build(ds, views=views, image_size=64)
n = 40; score = [4, 11, 24, 27]; fit = [e for e in range(n) if e not in score]
states = P.read_states(ds, range(n)); groups = P.task_state_groups("reacher_blind", states[0].shape[1])
feats = {}
masks = {"all": None, "R": torch.tensor([True, False]), "L": torch.tensor([False, True])}
for ep in range(n):
    d = cache.episode(ep)
    imgs = torch.from_numpy(np.asarray(d["images"]))[None]
    a = torch.from_numpy(np.asarray(d["action"], np.float32))[None]
    prev = torch.zeros_like(a); prev[:, 1:] = a[:, :-1]
    isf = torch.zeros(1, a.shape[1], dtype=torch.bool); isf[:, 0] = True
    with torch.no_grad():
        emb = wm.encoder(wm.encoder_input(imgs.reshape(-1, *imgs.shape[2:]), None)).float().reshape(1, a.shape[1], 2, -1)
        for name, m in masks.items():
            mask = None if m is None else m.expand(1, a.shape[1], 2)
            for filt in ("mode", "sample"):
                h, z, post, _ = wm.rssm.observe(emb, prev, isf, mask, sample=(filt == "sample"))
                for read in ("z", "Ez"):
                    zz = z if read == "z" else lat.expectation(post)
                    feats.setdefault((name, filt, read), []).append(torch.cat([h, zz], -1)[0].numpy())
print(run)
for key, f in feats.items():
    r2, _ = P.fit_and_score([f[e] for e in fit], [states[e] for e in fit], [f[e] for e in score], [states[e] for e in score], groups)
    print(f"{key[0]:3s} filter={key[1]:6s} z={key[2]:2s}  " + "  ".join(f"{k} {v:+.2f}" for k, v in r2.items()) + f"  mean {P.mean_r2(r2):+.2f}")
print("5-fold cross-validation over all 40 episodes (every target scored once)")
for key, f in feats.items():
    if key[2] != "z":
        continue
    r2 = P.cross_validated_r2(f, [states[e] for e in range(n)], groups, folds=5)
    print(f"{key[0]:3s} filter={key[1]:6s} z={key[2]:2s}  " + "  ".join(f"{k} {v:+.2f}" for k, v in r2.items()) + f"  mean {P.mean_r2(r2):+.2f}")
