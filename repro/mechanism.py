"""What the reverse process puts in the past slots, and what that does to the executed chunk.

Success rates are noisy (50 episodes: +-10 points); these two errors are cheap and far less so. On
held-out expert demonstrations (seeds HELD_OUT_SEED_BASE + i, disjoint from the training demos and
from the evaluation episodes), every head of a task is queried on every k-th frame's window, and the
sampled tokens are compared with the expert's actions (normalised to [-1, 1], mean squared error):

  past    tokens 0..To-2 against the true past actions (NaN for a zeroed-input no-PTP head: no value)
  chunk   the executed tokens To-1 .. To-1+chunk-1 against the expert's next actions
  chunk, past given   the same with the past slots overwritten, at every denoising step, by the true past
          actions noised to that step: the paper's no-PTP training input, so the train/test gap is closed

and "random past" is the past error of a random other window's true actions: what knowing nothing scores.
For a head with trained past tokens, "verify" asks what PTP self-verification can pick: B candidates per
window, and the executed chunk's error of the verified pick (infer.verify_select against the true past), of a
random candidate, and of the best one, with how well the verification score ranks the candidates' chunks.
"Reliance" is how much a head's current and future tokens lean on what the past slots hold in training:
their epsilon loss with the past slots' inputs replaced by pure noise, over the loss with the noised true
past actions (the same noise draws); 1 means the past inputs are ignored. For a head whose observation
tokens carry the past actions (head.py --past-actions, the paper's A.3), "swapped" is the executed chunk's error
with each window's past actions replaced by another window's, at the same draws: how much the chunk copies them.

    python -m repro.mechanism --task lh_aloha                # every head_*.pt of runs/lh_aloha/
    python -m repro.mechanism --task lh_aloha --heads h16_ptp_s0,h16_noptp_s0

Writes runs/<task>/mechanism.json (one entry per head) and prints a table.
"""
from __future__ import annotations

import glob
import json
import os
import sys
from dataclasses import dataclass, field

import numpy as np
import torch

import cache
import cli
import data
import encoder as encoder_lib
import envs
import head
import infer
import policy
import variants
from repro.jobs import read_json

HELD_OUT_SEED_BASE = 2_000_000  # demos 0.. train, 1,000,000.. evaluate, these are neither


@dataclass
class Config:
    task: str = field(default="lh_aloha", metadata={"help": "task: reads runs/<task>/"})
    runs: str = field(default="runs", metadata={"help": "root folder of all artefacts"})
    heads: str = field(default="", metadata={"help": "comma-separated head names (default: every head_*.pt)"})
    episodes: int = field(default=10, metadata={"help": "held-out expert demonstrations"})
    every: int = field(default=6, metadata={"help": "query the window of every k-th frame"})
    chunk: int = field(default=8, metadata={"help": "executed tokens compared (infer.py's --chunk)"})
    seed: int = field(default=0, metadata={"help": "seed of the diffusion noise"})
    verify_samples: int = field(default=10, metadata={"help": "B candidates a PTP head's verification picks among "
                                                               "(1: skip)"})


def held_out_demos(task, n, image_size, styles=1):
    """n successful expert episodes from seeds HELD_OUT_SEED_BASE + i, with the training demos' styles -> dict
    like a demos.npz."""
    env, eps, seeds, seed = envs.make(task, image_size=image_size), [], [], HELD_OUT_SEED_BASE
    while len(eps) < n:
        ok, arrays = envs.run_expert(env, seed, styles=styles)
        if ok:
            eps.append(arrays)
            seeds.append(seed)
        seed += 1
    env.close()
    out = {k: np.concatenate([e[k] for e in eps]) for k in ("image", "proprio", "action")}
    out["episode_ends"], out["seeds"] = np.cumsum([len(e["action"]) for e in eps]), np.array(seeds)
    return out


@torch.no_grad()
def reliance(model, sched, obs, true, valid, generator):
    """Future-token epsilon loss with the past inputs replaced by pure noise, over the loss with the noised
    true past actions, at the same draws. obs (N, To, E+P), true (N, H, A), valid (N, H) -> float."""
    N, k = true.shape[0], model.cfg.n_obs - 1
    eps, t = torch.randn(true.shape, generator=generator), torch.randint(0, sched.T, (N,), generator=generator)
    x, fed, memory = sched.add_noise(true, eps, t), model.fed_tokens(valid)[..., None], model.encode_obs(obs)
    noised = torch.cat([torch.randn(x[:, :k].shape, generator=generator), x[:, k:]], dim=1)
    loss = lambda inp: float(((model(inp * fed, t, memory) - eps)[:, k:] ** 2).mean())
    return loss(noised) / loss(x)


@torch.no_grad()
def verify_gain(model, sched, obs, true, valid, cur, B, generator):
    """What PTP self-verification can pick among B candidates of each held-out window, by their executed chunk's
    error: the verified pick (infer.verify_scores against the true past), a random one (the mean), the best one
    (an oracle), and how well the verification score ranks them (Pearson r per window, averaged)."""
    k = model.cfg.n_obs - 1
    cands = policy.sample_actions(model, sched, obs, B, generator, past_valid=valid[:, :k])  # (n, B, H, A)
    score = infer.verify_scores(cands, true[:, :k], valid[:, :k])  # (n, B)
    pick = score.argmin(dim=1)  # (n,): infer.verify_select's pick
    chunk = ((cands[:, :, cur] - true[:, None, cur]) ** 2).mean((-1, -2))  # (n, B)
    z = lambda v: (v - v.mean(1, keepdim=True)) / (v.std(1, keepdim=True) + 1e-12)
    ranks = lambda v: v.argsort(1).argsort(1).float()  # (n, B): each candidate's rank within its window
    picked, rand, best = chunk[torch.arange(len(pick)), pick], chunk.mean(1), chunk.min(1).values  # (n,) each
    return {"samples": B, "chunk_mse_picked": float(picked.mean()), "chunk_mse_random": float(rand.mean()),
            "chunk_mse_best": float(best.mean()), "score_chunk_r": float((z(score) * z(chunk)).sum(1).div(B - 1).mean()),
            "score_chunk_rank_r": float((z(ranks(score)) * z(ranks(chunk))).sum(1).div(B - 1).mean()),
            "past_err_spread": float((score / k).std(1).mean()),  # how far the candidates' pasts differ
            "captured": captured(picked, rand, best, generator)}


def captured(picked, rand, best, generator, n_boot=1000):
    """The share of the headroom (a random candidate's error minus the oracle's) the pick removes, with a 95%
    bootstrap interval over the windows. picked, rand, best (n,) -> [share, low, high]."""
    share = lambda i: float((rand[i] - picked[i]).sum() / (rand[i] - best[i]).sum().clamp(min=1e-12))
    n = len(picked)
    boot = sorted(share(torch.randint(0, n, (n,), generator=generator)) for _ in range(n_boot))
    return [share(torch.arange(n)), boot[int(0.025 * n_boot)], boot[int(0.975 * n_boot) - 1]]


@torch.no_grad()
def measure(path, demos, emb, cfg):
    """One head -> its errors on the held-out windows (see the module docstring)."""
    model, sched, ckpt = head.load_head(path)  # the default sampler: DDPM
    kept = variants.Probe(model, sched, keep_untrained=True)  # the past slots as the reverse process left them
    hc, st = ckpt["config"], ckpt["stats"]
    To, s, F = hc["history"], hc["subsample"], hc["future"]
    act = data.normalize(torch.as_tensor(demos["action"], dtype=torch.float32), st["action"])  # (N, A)
    prop = data.normalize(torch.as_tensor(demos["proprio"], dtype=torch.float32), st["proprio"])  # (N, P)
    win = {k: torch.from_numpy(v) for k, v in data.window_indices(demos["episode_ends"], To, s, F).items()}
    rows = torch.arange(0, len(act), cfg.every)
    oi, ai = win["obs_idx"][rows], win["act_idx"][rows]  # (n, To), (n, H)
    extra = torch.from_numpy(variants.nuisance_frames(demos["seeds"], demos["episode_ends"], hc.get("nuisance", 0)))
    obs = variants.obs_features(emb[oi], prop[oi], extra[oi])  # (n, To, E+n+P)
    frames_only, past_real = obs, ~win["obs_pad"][rows, :-1]
    if hc.get("past_actions"):
        obs = head.with_past_actions(obs, act[oi[:, :-1]], past_real)
    valid = ~win["act_pad_before"][rows]  # (n, H)
    g = torch.Generator().manual_seed(cfg.seed)
    cand = policy.sample_actions(kept, sched, obs, 1, g, past_valid=valid[:, :To - 1])[:, 0]  # (n, H, A)
    true = act[ai]  # (n, H, A)
    err = ((cand - true) ** 2).mean(-1)  # (n, H)
    past_ok = valid[:, :To - 1] & err[:, :To - 1].isfinite()
    cur = slice(To - 1, To - 1 + cfg.chunk)
    chunk_mse = lambda actions: float(((actions - true) ** 2).mean(-1)[:, cur].mean())  # (n, H, A): executed tokens
    out = {"head": path, "head_hash": cli.file_hash(path), "history": To, "n_windows": len(rows),
           "past_mse": float(err[:, :To - 1][past_ok].mean()) if past_ok.any() else None,
           "chunk_mse": chunk_mse(cand)}
    shuffled = true[torch.randperm(len(rows), generator=torch.Generator().manual_seed(1))]
    out["random_past_mse"] = float(((shuffled - true) ** 2).mean(-1)[:, :To - 1][valid[:, :To - 1]].mean())
    if hc.get("past_actions"):  # A.3: does the executed chunk lean on the past actions in the tokens?
        other = oi[torch.randperm(len(rows), generator=torch.Generator().manual_seed(2))]  # another window's
        mixed = head.with_past_actions(frames_only, act[other[:, :-1]], past_real)
        cand_mixed = policy.sample_actions(kept, sched, mixed, 1, torch.Generator().manual_seed(cfg.seed),
                                           past_valid=valid[:, :To - 1])[:, 0]  # cand's draws
        out["chunk_mse_past_actions_swapped"] = chunk_mse(cand_mixed)
    if hc["past_tokens"] > 0 and not hc["regression"] and cfg.verify_samples > 1:  # trained past tokens to verify
        out["verify"] = verify_gain(model, sched, obs, true, valid, cur, cfg.verify_samples,
                                    torch.Generator().manual_seed(cfg.seed + 1))  # own draws: the rest stays as it was
    if not hc["regression"]:
        given = policy.sample_actions(variants.Probe(model, sched, past_given=true[:, :To - 1]), sched, obs, 1, g,
                                      past_valid=valid[:, :To - 1])[:, 0]  # (n, H, A)
        out["chunk_mse_past_given"] = chunk_mse(given)
        out["reliance"] = reliance(model, sched, obs, true, valid, g)
    return out


def main(cfg: Config):
    cli.check_task(cfg.task)
    for flag in ("episodes", "every", "chunk", "verify_samples"):
        cli.check_range("--" + flag.replace("_", "-"), getattr(cfg, flag), 1)
    tdir = data.task_dir(cfg.runs, cfg.task)
    names = [n for n in cfg.heads.split(",") if n]
    paths = [os.path.join(tdir, f"head_{n}.pt") for n in names] or sorted(
        p for p in glob.glob(os.path.join(tdir, "head_*.pt")) if not p.endswith(".resume.pt"))
    missing = [p for p in paths if not os.path.exists(p)]
    if missing or not paths:
        raise cli.UserError(f"no head at {missing[0] if missing else tdir + '/head_*.pt'}; train one with: "
                            f"python head.py --task {cfg.task}")
    enc, _ = encoder_lib.load_encoder(os.path.join(tdir, "encoder.pt"), "cpu", cfg.task)
    trained = data.demos_path(cfg.runs, cfg.task)
    styles = data.demo_settings(trained).get("styles", 1) if os.path.exists(trained) else 1  # as the heads learnt
    demos = held_out_demos(cfg.task, cfg.episodes, enc.cfg.image_size, styles)
    emb = torch.from_numpy(cache.embed_frames(enc, demos["image"])).float()  # (N, E)
    out = os.path.join(tdir, "mechanism.json")
    old = read_json(out)
    kept = lambda c: {k: v for k, v in c.items() if k not in ("heads", "runs", "verify_samples")}
    same = old and kept(old["config"]) == kept(vars(cfg))  # verify_samples adds an entry, changes no other
    results = old["results"] if same else {}  # measured with the same settings: keep the other heads' entries
    for p in paths:
        r = measure(p, demos, emb, cfg)
        results[infer.head_name_of(p)] = r
        fmt = lambda v: "  —  " if v is None else f"{v:.4f}"
        print(f"{infer.head_name_of(p):28s} past {fmt(r['past_mse'])} (random {r['random_past_mse']:.4f}) | "
              f"chunk {r['chunk_mse']:.4f} | chunk, past given {fmt(r.get('chunk_mse_past_given'))} | "
              f"reliance {fmt(r.get('reliance'))}")
        if "chunk_mse_past_actions_swapped" in r:
            print(f"{'':28s} past actions in the tokens: chunk {r['chunk_mse']:.4f} with the window's own, "
                  f"{r['chunk_mse_past_actions_swapped']:.4f} with another window's")
        if "verify" in r:
            v = r["verify"]
            print(f"{'':28s} verify B={v['samples']}: chunk picked {v['chunk_mse_picked']:.4f}, random "
                  f"{v['chunk_mse_random']:.4f}, best {v['chunk_mse_best']:.4f}; score-chunk r {v['score_chunk_r']:+.2f}"
                  + (f"; captured {v['captured'][0]:+.0%} of the headroom" if "captured" in v else ""))
    cli.atomic_write_bytes(out, json.dumps({"config": vars(cfg), "results": results}, indent=1).encode())
    print(f"-> {out}")


if __name__ == "__main__":
    sys.argv[0] = "python -m repro.mechanism"  # argparse names the command in --help as it is typed
    cli.run_main(main, cli.parse_config(Config, description=__doc__.split("\n")[0]))
