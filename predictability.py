"""The action-predictability diagnostic (paper Sec. 3 and App. B): does a policy act with the expert's memory?

Idea: how well does the current action follow from the previous ones alone? Train a 2-layer MLP to
predict a_t from the K previous actions a_{t-K..t-1} (K = 1 in the paper's main text, K = 15 in its
appendix) on some episodes of a set of rollouts, and measure its mean-squared error eps on the held-out
episodes (cross-validation by episode, --folds folds, median over them). Do the same on the expert demos. The ratio

    ratio = eps_expert / eps_policy      > 1: the policy is MORE predictable than the expert (a copycat)
                                         < 1: its actions depend on its past less than the expert's do

is what the paper plots (no-PTP diffusion policies: 10x-100x below 1; full PTP: about 1).

    one training pair, K = 3          a[t-3] a[t-2] a[t-1]  ->  a[t]      (inside one episode only)

Reads   runs/<task>/demos.npz (the expert), runs/<task>/eval_<name>_<B>.npz (executed actions, infer.py)
Writes  the table on stdout; with --out, a JSON with each file's hash (for the experiment scripts)

    python predictability.py --task lh_aloha --rollouts runs/lh_aloha/eval_h16_ptp_s0_1.npz,runs/lh_aloha/eval_h16_noptp_s0_1.npz

Actions are scaled to [-1, 1] with the EXPERT's min/max for every file, so the errors of all policies
are in the same units.
PITFALL: split by episode, never by step: neighbouring steps of one episode are nearly the same pair,
and a step-wise split measures memorisation instead of predictability.
PITFALL: a failed rollout idles to the time limit, which is easy to predict; the expert's demos all
succeed, so --episodes success compares like with like.
"""
from __future__ import annotations

import json
import os
from dataclasses import dataclass, field

import numpy as np
import torch
import torch.nn as nn

import cli
import data


@dataclass
class Config:
    """Action predictability of expert demos and policy rollouts, and the ratio eps_expert / eps_policy."""
    task: str = field(default="lh_aloha", metadata={"help": "task: its demos.npz is the expert"})
    runs: str = field(default="runs", metadata={"help": "root folder of all artefacts"})
    rollouts: str = field(default="", metadata={"help": "comma-separated eval_*.npz files written by infer.py"})
    windows: str = field(default="1,15", metadata={"help": "K: comma-separated numbers of previous actions"})
    steps: int = field(default=1500, metadata={"help": "optimiser steps of each MLP"})
    folds: int = field(default=5, metadata={"help": "cross-validation folds, by episode (the median is kept)"})
    seed: int = field(default=0, metadata={"help": "seed of the episode split and the MLP"})
    episodes: str = field(default="all", metadata={"help": "which rollout episodes (a failed one runs to the time "
                                                             "limit)", "choices": ["all", "success", "fail"]})
    out: str = field(default="", metadata={"help": "also write the results as JSON here"})


def pairs(actions, episode_ends, K):
    """actions (N, A), episode_ends (n_ep,) cumulative -> X (M, K*A) previous K actions, Y (M, A), ep (M,)."""
    X, Y, ep, start = [], [], [], 0
    for e, end in enumerate(episode_ends):
        a = actions[start:end]                                          # (T, A): one episode
        start = end
        if len(a) <= K:
            continue
        idx = np.arange(K, len(a))                                      # every t with K previous actions
        X.append(np.stack([a[idx - K + j] for j in range(K)], axis=1).reshape(len(idx), -1))
        Y.append(a[idx])
        ep.append(np.full(len(idx), e))
    return np.concatenate(X), np.concatenate(Y), np.concatenate(ep)


def keep_episodes(actions, episode_ends, keep):
    """actions (N, A), episode_ends (n_ep,) cumulative, keep (n_ep,) bool -> the kept episodes' actions and ends."""
    starts = np.r_[0, episode_ends[:-1]]
    segs = [actions[s:e] for s, e, k in zip(starts, episode_ends, keep) if k]
    return np.concatenate(segs), np.cumsum([len(a) for a in segs])


def holdout_error(actions, episode_ends, K, steps=Config.steps, seed=Config.seed, folds=Config.folds, hidden=256,
                  batch=256):
    """Cross-validated by episode: split the episodes into `folds` groups; for each, train a 2-layer MLP
    a[t-K..t-1] -> a[t] on the others and take its MSE (mean over dims) on that group. -> the MEDIAN over
    folds. actions (N, A) float, already in the units to compare.
    PITFALL: one split is not enough: an unusual held-out episode can make its MLP extrapolate badly and
    the error jump; the median over folds is robust to such a fold, and every episode is held out once."""
    X, Y, ep = pairs(np.asarray(actions, np.float32), np.asarray(episode_ends), K)
    episodes = np.random.default_rng(seed).permutation(np.unique(ep))
    if len(episodes) < folds:
        raise cli.UserError(f"need at least {folds} episodes longer than K={K} steps to cross-validate")
    errors = []
    for f, held in enumerate(np.array_split(episodes, folds)):
        test = np.isin(ep, held)
        Xtr, Ytr, Xte, Yte = (torch.from_numpy(v) for v in (X[~test], Y[~test], X[test], Y[test]))
        torch.manual_seed(seed + f)
        mlp = nn.Sequential(nn.Linear(X.shape[1], hidden), nn.ReLU(), nn.Linear(hidden, Y.shape[1]))
        opt = torch.optim.Adam(mlp.parameters(), lr=1e-3)
        sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, steps)
        gen = torch.Generator().manual_seed(seed + f)
        for _ in range(steps):
            i = torch.randint(0, len(Xtr), (min(batch, len(Xtr)),), generator=gen)
            loss = ((mlp(Xtr[i]) - Ytr[i]) ** 2).mean()
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            sched.step()
        with torch.no_grad():
            errors.append(float(((mlp(Xte) - Yte) ** 2).mean()))
    return float(np.median(errors))


def measure(cfg: Config, quiet=False) -> dict:
    cli.check_task(cfg.task)
    cli.check_range("--steps", cfg.steps, 1)
    cli.check_range("--folds", cfg.folds, 2, 20)
    try:
        windows = [int(k) for k in cfg.windows.split(",")]
    except ValueError:
        raise cli.UserError(f"--windows must be comma-separated integers like 1,15 (got {cfg.windows!r})")
    for k in windows:
        cli.check_range("--windows", k, 1, 64)
    rollouts = {}                                                         # file -> (actions, episode ends)
    for f in (f for f in cfg.rollouts.split(",") if f):  # all read and checked before the first fit
        if not os.path.isfile(f):
            raise cli.UserError(f"--rollouts: {f} does not exist; infer.py writes it (python infer.py ...)")
        with np.load(f) as z:
            act, ends = z["action"], z["episode_ends"]
            keep = None if cfg.episodes == "all" else z["success"].astype(bool) == (cfg.episodes == "success")
        if keep is not None:  # PITFALL: a failed episode idles to the time limit, which is easy to predict
            if keep.sum() < cfg.folds:
                raise cli.UserError(f"--episodes {cfg.episodes}: {f} has {keep.sum()} such episodes, and "
                                    f"{cfg.folds} folds need at least {cfg.folds}; pass --episodes all")
            act, ends = keep_episodes(act, ends, keep)
        rollouts[f] = act, ends
    demos = data.load_demos(data.demos_path(cfg.runs, cfg.task), task=cfg.task)
    stats = data.minmax_stats(demos["action"])                            # the expert's units, for every file
    scale = lambda a: data.normalize(np.asarray(a, np.float32), stats)
    out = {"task": cfg.task, "windows": windows, "steps": cfg.steps, "folds": cfg.folds, "seed": cfg.seed,
           "episodes": cfg.episodes,
           "expert": {"file": data.demos_path(cfg.runs, cfg.task), "hash": demos["hash"],
                      "eps": {str(k): holdout_error(scale(demos["action"]), demos["episode_ends"], k, cfg.steps,
                                                    cfg.seed, cfg.folds) for k in windows}},
           "rollouts": {}}
    for f, (act, ends) in rollouts.items():
        eps = {str(k): holdout_error(scale(act), ends, k, cfg.steps, cfg.seed, cfg.folds) for k in windows}
        out["rollouts"][f] = {"hash": cli.file_hash(f), "eps": eps,
                              "ratio": {k: out["expert"]["eps"][k] / max(e, 1e-12) for k, e in eps.items()}}
    if not quiet:
        print(f"{'actions':48s} " + " ".join(f"eps K={k:<3d} ratio K={k:<3d}" for k in windows))
        print(f"{'expert demos':48s} " + " ".join(f"{out['expert']['eps'][str(k)]:9.5f} {1:11.2f}" for k in windows))
        for f, r in out["rollouts"].items():
            print(f"{os.path.basename(f):48s} " + " ".join(f"{r['eps'][str(k)]:9.5f} {r['ratio'][str(k)]:11.2f}"
                                                             for k in windows))
    if cfg.out:
        cli.atomic_write_bytes(cfg.out, json.dumps(out, indent=1).encode())
    return out


if __name__ == "__main__":
    cli.run_main(measure, cli.parse_config(Config))
