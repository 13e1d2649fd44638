"""Inference and evaluation: roll out a trained head with the ORIGINAL encoder and PTP self-verification.

Idea: at every query the policy draws B candidate action sequences in one batched call; each one
also reconstructs the past actions (PTP), and the candidate whose reconstruction best matches the
actions the robot really executed is the one run (paper eq. 3). `--select random` is the control.

Reads   runs/<task>/head_<name>.pt, runs/<task>/encoder.pt (the head records which one it used)
Writes  runs/<task>/eval_<name>_<B>.json  (config, hashes of head and encoder, seconds; per episode: seed, success, steps,
                                          outcome (envs: how it ended, e.g. "at the WRONG peg");
                                          flags off their defaults add to the name: _random, _chunk1, _n200, ...)
        runs/<task>/eval_<name>_<B>.npz   (executed actions of every episode, for the diagnostics)
        runs/<task>/eval_<name>_<B>_ep<i>_<success|fail>.gif  (the first --gifs episodes)

    python infer.py --samples 5                   # default head: runs/lh_aloha/head_h16_ptp_s0.pt
    python infer.py --samples 1 --head runs/lh_aloha/head_h2_ptp_s0.pt     # or: --history 2
    python infer.py --samples 1 --corrupt-history shuffle                  # the history diagnostic

The cost is the policy queries: DDPM (the default, diffusion.SAMPLER) calls the network T times per query,
DDIM --denoise-steps times; closed loop (--chunk 1) queries at every control step.

One query at time t (To = 4, s = 3 drawn), then `chunk` actions are executed open loop:

    time        t-9    t-6    t-3    t      t+1 ... t+7   t+8 ...
    frames      o      o      o      o                         embeddings from the history buffer
    candidate   a^     a^     a^     a^     a^  ... a^    a^   (B of them, one batched call)
    verify      |<- vs executed a ->|                          argmin of the squared error
    executed                         a      a   ... a          chunk = 8; next query at t+8

All N evaluation episodes run in lockstep, so one policy call serves every live episode; each
control step encodes only the newest frame of each episode (a history buffer holds the rest). Each
episode draws its noise from its own generators, so its rollout is the same whatever N is.
"""
from __future__ import annotations

import json
import math
import os
import time
from dataclasses import asdict, dataclass, field
from types import SimpleNamespace

import numpy as np
import torch
from tqdm import tqdm

import cli
import data
import diffusion
import encoder as encoder_lib
import envs
import head
import policy
import variants


@dataclass
class Config(variants.EvalVariants):
    """Evaluate a trained head on held-out seeds, with PTP self-verification (our diagnostics' flags: variants.py)."""
    task: str = field(default="lh_aloha", metadata={"help": "task: lh_aloha, lh_square, square or lh_aloha_region"})
    runs: str = field(default="runs", metadata={"help": "root folder of all artefacts"})
    head: str = field(default="", metadata={"help": "head checkpoint (default runs/<task>/head_h<history>_ptp_s0.pt)"})
    history: int = field(default=0, metadata={"help": "To of the head: picks the default --head (0: 16), else "
                                                      "must match the --head given (0: any)"})
    samples: int = field(default=5, metadata={"help": "B: candidates per query (1 = plain sampling)"})
    select: str = field(default="ptp", metadata={"help": "ptp: verify past tokens; random: control",
                                                  "choices": ["ptp", "random"]})
    chunk: int = field(default=8, metadata={"help": "actions executed per query (1 = closed loop)"})
    episodes: int = field(default=50, metadata={"help": "held-out episodes (seeds EVAL_SEED_BASE + i)"})
    method: str = field(default=diffusion.SAMPLER, metadata={
        "help": "sampler: ddpm (all T stochastic steps, as the paper's code) or ddim (--denoise-steps "
                "deterministic steps: cheaper, but it can mistime grasps; see diffusion.py)",
        "choices": ["ddpm", "ddim"]})
    denoise_steps: int = field(default=diffusion.DDIM_STEPS, metadata={"help": "DDIM steps (DDPM always uses all T)"})
    eta: float = field(default=0.0, metadata={"help": "DDIM's noise: 0 deterministic, 1 DDPM-like stochastic "
                                                      "candidates in --denoise-steps steps (--method ddim only)"})
    seed: int = field(default=0, metadata={"help": "seed of the diffusion noise and random picks"})
    gifs: int = field(default=4, metadata={"help": "write GIFs of the first N episodes"})
    gif_size: int = field(default=160, metadata={"help": "GIF frame size"})
    device: str = field(default="cpu", metadata={"help": "cpu or cuda"})


def wilson(k: int, n: int, z: float = 1.96):
    """95% Wilson score interval of a success rate k/n (sound near 0 and 1, unlike p +- 2 sd)."""
    if n == 0:
        return 0.0, 1.0
    p = k / n
    mid = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return max(0.0, mid - half), min(1.0, mid + half)


def sampler_name(method: str, denoise_steps: int, eta: float = 0.0) -> str:
    """ddpm (always all T steps, whatever denoise_steps says), or ddim<steps>, with _eta<eta> when it is stochastic."""
    return "ddpm" if method == "ddpm" else f"ddim{denoise_steps}" + (f"_eta{eta:g}" if eta else "")


def output_stem(cfg: Config, head_name: str) -> str:
    extra = "" if cfg.select == Config.select else f"_{cfg.select}"
    extra += "" if cfg.chunk == Config.chunk else f"_chunk{cfg.chunk}"
    sampler = sampler_name(cfg.method, cfg.denoise_steps, cfg.eta)
    extra += "" if sampler == sampler_name(Config.method, Config.denoise_steps) else f"_{sampler}"
    extra += variants.eval_name_part(cfg)  # _shuffle, _truncate, _pastgiven
    extra += "" if cfg.seed == Config.seed else f"_seed{cfg.seed}"
    extra += "" if cfg.episodes == Config.episodes else f"_n{cfg.episodes}"  # never overwrite the default-size eval
    return os.path.join(cfg.runs, cfg.task, f"eval_{head_name}_{cfg.samples}{extra}")


def check_config(cfg: Config):
    """Every flag that does not need the checkpoint, before anything is loaded or run."""
    cli.check_task(cfg.task)
    if cfg.history != 0:
        cli.check_range("--history", cfg.history, 2)
    cli.check_range("--samples", cfg.samples, 1, 256)
    cli.check_range("--episodes", cfg.episodes, 1, 10_000)
    cli.check_range("--denoise-steps", cfg.denoise_steps, 1, diffusion.DiffusionSchedule().T)
    cli.check_range("--eta", cfg.eta, 0.0, 1.0)
    if cfg.eta and cfg.method != "ddim":
        raise cli.UserError(f"--eta {cfg.eta:g} is DDIM's noise: add --method ddim (DDPM is stochastic already)")
    cli.check_range("--gifs", cfg.gifs, 0)
    cli.check_range("--gif-size", cfg.gif_size, 16, 1024)
    cli.check_range("--chunk", cfg.chunk, 1)  # the upper bound, F + 1, comes with the head
    cli.check_range("--seed", cfg.seed, 0)
    variants.check_eval(cfg)


# ------------------------------------------------------------------ ALGO LOGIC: SELF-VERIFICATION
def verify_scores(candidates, executed_past, past_valid):
    """Each candidate's verification score (paper eq. 3): sum over valid past positions of ||a_hat_tau - a_tau||^2
    (normalised actions). candidates (N,B,H,A), executed_past (N,To-1,A) at the subsampled past times,
    past_valid (N,To-1) bool (False before the episode start) -> (N,B). NaN candidate tokens (never trained:
    no-PTP) are skipped too, so every no-PTP candidate scores 0."""
    k = executed_past.shape[1]  # To-1 past tokens
    past = candidates[:, :, :k]  # (N, B, To-1, A)
    valid = past_valid[:, None] & past.isfinite().all(-1)  # (N, B, To-1)
    err = ((past - executed_past[:, None]) ** 2).sum(-1)  # (N, B, To-1)
    err = torch.where(valid, err, torch.zeros_like(err))  # where, not *: padding may hold NaN
    return err.sum(-1)  # (N, B)


def verify_select(candidates, executed_past, past_valid):
    """PTP self-verification: the index (N,) of each query's candidate with the lowest verify_scores. No valid
    past (no-PTP, or an episode's first query) -> all ties -> candidate 0 (argmin takes the first)."""
    return verify_scores(candidates, executed_past, past_valid).argmin(dim=1)


def head_path(cfg: Config) -> str:
    """--head, or the default head of --history (0: head.py's default) under --runs/--task."""
    return cfg.head or os.path.join(cfg.runs, cfg.task, f"head_h{cfg.history or head.Config.history}_ptp_s0.pt")


def load_policy(cfg: Config, device):
    """Head + the encoder it was trained with; refuses a head of another task, history or encoder."""
    history = cfg.history or head.Config.history  # of the default head
    path = head_path(cfg)
    make = f"python head.py --task {cfg.task} " + ("(with the flags it was trained with)" if cfg.head else
                                                    f"--history {history}")
    model, _, ckpt = head.load_head(path, device, make)
    hc, F = ckpt["config"], ckpt["config"]["future"]
    if not 1 <= cfg.chunk <= F + 1:  # the one flag whose bound comes with the head: checked before the encoder
        raise cli.UserError(f"--chunk must be between 1 and {F + 1} (the current + {F} future tokens), got {cfg.chunk}")
    if hc["task"] != cfg.task:
        raise cli.UserError(f"{path} is a head for task {hc['task']!r}, not --task {cfg.task!r}; pass "
                            f"--task {hc['task']}, or a head from {os.path.join(cfg.runs, cfg.task)}")
    if cfg.history and hc["history"] != cfg.history:
        raise cli.UserError(f"{path} is a head with --history {hc['history']}, not --history {cfg.history}; "
                            f"pass the head you mean, or --history {hc['history']}")
    # a head copied over another's file name would be evaluated (and its results filed) as the wrong variant
    trained_as, stem = hc.get("name") or head.variant_name(SimpleNamespace(**hc)), head_name_of(path)
    if os.path.basename(path).startswith("head_") and trained_as != stem:
        raise cli.UserError(f"{path} holds the head trained as {trained_as!r}, not {stem!r} (renamed or copied "
                            f"over?); give it back its name head_{trained_as}.pt")
    enc_path = os.path.join(cfg.runs, cfg.task, "encoder.pt")
    enc, _ = encoder_lib.load_encoder(enc_path, device, cfg.task)
    if ckpt.get("encoder_hash") != cli.file_hash(enc_path):
        raise cli.UserError(f"{path} was trained on features of another encoder than {enc_path}; retrain it "
                            f"with: python head.py --task {cfg.task} --history {hc['history']}")
    return path, model, diffusion.DiffusionSchedule(method=cfg.method, steps=cfg.denoise_steps, eta=cfg.eta), ckpt, enc


def head_name_of(path: str) -> str:  # runs/x/head_h16_ptp_s0.pt -> h16_ptp_s0; other names: the file stem
    stem = os.path.splitext(os.path.basename(path))[0]
    return stem[len("head_"):] if stem.startswith("head_") else stem


@torch.no_grad()
def evaluate(cfg: Config, quiet: bool = False) -> dict:
    """Roll the head out on cfg.episodes held-out seeds, write the rollouts, GIFs and summary -> the summary."""
    check_config(cfg)
    t0, device = time.perf_counter(), cli.pick_device(cfg.device)
    path, model, sched, ckpt, enc = load_policy(cfg, device)
    head_hash = cli.file_hash(path)
    cli.check_writable(os.path.join(cfg.runs, cfg.task))  # now, not after the rollouts
    pool = [envs.make(cfg.task, image_size=enc.cfg.image_size) for _ in range(cfg.episodes)]
    seeds = [data.EVAL_SEED_BASE + i for i in range(cfg.episodes)]
    run = rollout(cfg, pool, seeds, model, sched, enc, ckpt, device, desc=f"eval {os.path.basename(path)}", quiet=quiet)
    for env in pool:
        env.close()
    run.seconds = time.perf_counter() - t0  # the evaluation's own wall time, which its records report
    return save_results(cfg, path, head_hash, ckpt, run, quiet)


def episode_generators(seed: int, seeds, device):
    """-> (noise_gen, pick_gen): two torch.Generators per episode, seeded by (--seed, the episode's seed).

    Every random number of episode i comes from ITS OWN two generators: the diffusion noise from noise_gen[i],
    random picks and shuffles from pick_gen[i]. So an episode's rollout does not depend on the other episodes
    in the batch: a 200-episode evaluation starts with the same 50 episodes as a 50-episode one, and
    --select ptp/random draw the same candidates.
    PITFALL: with ONE generator for the whole batch, the noise an episode gets depends on how many
    episodes are still running, i.e. on N and on every other episode's outcome."""
    episode_gen = lambda sd, k: torch.Generator(device).manual_seed(
        int(np.random.SeedSequence([seed, sd, k]).generate_state(1)[0]))  # k: 0 noise, 1 picks
    return [episode_gen(sd, 0) for sd in seeds], [episode_gen(sd, 1) for sd in seeds]


def start(cfg: Config, pool, seeds, model, enc, ckpt, device):
    """Reset every episode -> the rollout's state: the observations, the history buffers, the generators."""
    hc, N, T = ckpt["config"], len(pool), pool[0].max_steps
    noise_gen, pick_gen = episode_generators(cfg.seed, seeds, device)
    obs = [env.reset(seed=sd)[0] for env, sd in zip(pool, seeds)]
    E, P, A = enc.cfg.emb_dim, len(obs[0]["proprio"]), model.cfg.action_dim
    return SimpleNamespace(
        obs=obs, T=T, live=np.ones(N, bool), noise_gen=noise_gen, pick_gen=pick_gen,
        emb=torch.zeros(N, T + 1, E, device=device),       # history buffer: one embedding per step and episode
        prop=torch.zeros(N, T + 1, P, device=device),      # normalised proprio, same layout
        extra=variants.rollout_nuisance(seeds, T + 1, hc.get("nuisance", 0), device),  # (N, T+1, n), n = 0: none
        offsets=torch.as_tensor(data.window_offsets(hc["history"], hc["subsample"], 0)[0], device=device),  # (To,)
        chosen=torch.zeros(N, cfg.chunk, A, device=device),  # the chunk being executed
        run=SimpleNamespace(result=[None] * N, done_act=torch.zeros(N, T, A, device=device),  # normalised, executed
                            frames={i: [pool[i].render(cfg.gif_size)] for i in range(min(cfg.gifs, N))},
                            query_s=0.0, n_queries=0, episode_queries=0))


def encode_newest(st, ti, idx, t, enc, stats, device):
    """Only the new frame of each live episode goes through the encoder, into the history buffers at step t."""
    imgs = torch.from_numpy(np.stack([st.obs[i]["image"] for i in idx])).to(device)          # (n, S, S, 3)
    st.emb[ti, t] = enc(imgs)                                                                 # (n, E)
    st.prop[ti, t] = data.normalize(torch.as_tensor(np.stack([st.obs[i]["proprio"] for i in idx]), device=device),
                                    stats["proprio"])                                         # (n, P)


def query(cfg: Config, st, ti, idx, t, model, sched, hc):
    """The policy query at step t for the live episodes ti: their tokens from the buffers, B candidates, the pick;
    its chunk goes into st.chosen."""
    To, s, done_act = hc["history"], hc["subsample"], st.run.done_act
    times = t + st.offsets                                                    # (To,)
    ct = times.clamp(min=0)                                                   # before the start: the first frame
    valid = (times[:-1] >= 0).expand(len(idx), -1)                            # (n, To-1) past tokens that exist
    seen, valid = variants.corrupt(ct, valid, cfg.corrupt_history, s, [st.pick_gen[i] for i in idx])  # (n, To)
    rows = ti[:, None]
    tokens = variants.obs_features(st.emb[rows, seen], st.prop[rows, seen], st.extra[rows, seen])  # (n, To, E+n+P)
    if hc.get("past_actions"):                                                # paper A.3: + the executed actions
        tokens = head.with_past_actions(tokens, done_act[rows, seen[:, :-1]], valid)
    q0 = time.perf_counter()
    cand, pick = query_policy(cfg, model, sched, tokens, valid, done_act[ti][:, ct[:-1]],
                              [st.noise_gen[i] for i in idx], [st.pick_gen[i] for i in idx])
    st.run.query_s += time.perf_counter() - q0
    st.run.n_queries += 1
    st.run.episode_queries += len(idx)
    plan = cand[torch.arange(len(idx), device=ti.device), pick, To - 1:]      # (n, F+1, A): from step t on
    st.chosen[ti] = plan[:, :cfg.chunk]
    variants.note_plan(st.run, ti, plan, cfg.chunk)                           # ours: does the pick switch plans?
    variants.branch(cfg, st, ti, t, cand, pick, To)                           # ours: --branch-at's candidate


def step_envs(cfg: Config, st, pool, seeds, ti, idx, t, stats):
    """Run action t % chunk of each live episode's chunk; record the ended episodes."""
    a_norm = st.chosen[ti, t % cfg.chunk]                                                    # (n, A)
    act = data.unnormalize(a_norm, stats["action"]).cpu().numpy()
    act, a_norm = variants.executed(cfg, st, seeds, idx, act, a_norm, stats["action"])       # ours: --action-noise
    st.run.done_act[ti, t] = a_norm                                                          # what was done
    for j, i in enumerate(idx):
        st.obs[i], _, terminated, truncated, info = pool[i].step(act[j])
        if i in st.run.frames:
            st.run.frames[i].append(pool[i].render(cfg.gif_size))
        if terminated or truncated:
            st.live[i] = False
            st.run.result[i] = episode_result(pool[i], seeds[i], info["success"], t + 1)


def rollout(cfg: Config, pool, seeds, model, sched, enc, ckpt, device, desc="eval", quiet=False):
    """All episodes in lockstep, one policy query for every live episode each cfg.chunk steps (see the
    timeline above). Each step encodes only the newest frame of each live episode into the history buffer.
    -> SimpleNamespace(result (per episode), done_act (N, T, A) normalised, frames (GIFs), query timings)."""
    st, stats = start(cfg, pool, seeds, model, enc, ckpt, device), ckpt["stats"]
    result = st.run.result
    bar = tqdm(range(st.T), desc=f"{desc} B={cfg.samples}", disable=quiet, mininterval=1.0)
    for t in bar:
        idx = np.flatnonzero(st.live)
        if len(idx) == 0:
            break
        ti = torch.as_tensor(idx, device=device)
        encode_newest(st, ti, idx, t, enc, stats, device)
        if t % cfg.chunk == 0:
            query(cfg, st, ti, idx, t, model, sched, ckpt["config"])
        step_envs(cfg, st, pool, seeds, ti, idx, t, stats)
        k = sum(r["success"] for r in result if r)
        bar.set_postfix(success=f"{k}/{sum(r is not None for r in result)}", live=int(st.live.sum()))
    for i in np.flatnonzero(st.live):                                   # the time limit ends the rest
        result[i] = episode_result(pool[i], seeds[i], pool[i].success, st.T)
    return st.run


def episode_result(env, seed, success, steps) -> dict:
    """One episode's entry of the results: how it ended, and which of the expert's ways it took (data.py --styles)."""
    route = env.route()
    return {"seed": seed, "success": bool(success), "steps": steps, "outcome": env.outcome(),
            **({"route": route} if route else {})}


def query_policy(cfg: Config, model, sched, tokens, valid, executed_past, noise_gens, pick_gens):
    """One batched policy query: B candidates per live episode, then the one to run.
    tokens (n, To, E+P), valid (n, To-1), executed_past (n, To-1, A) -> candidates (n, B, H, A), pick (n,)."""
    head_q = variants.eval_model(cfg, model, sched, executed_past)  # the head, or our diagnostic's view of it
    cand = policy.sample_actions(head_q, sched, tokens, cfg.samples, noise_gens, past_valid=valid)
    if cfg.select == "ptp":
        return cand, verify_select(cand, executed_past, valid)                            # (n,)
    return cand, torch.cat([torch.randint(0, cfg.samples, (1,), generator=g, device=g.device) for g in pick_gens])


def save_results(cfg: Config, path, head_hash, ckpt, run, quiet=False) -> dict:
    """The rollouts (.npz), the first GIFs and the summary (.json) under output_stem -> the summary."""
    result, N, stats = run.result, len(run.result), ckpt["stats"]
    k = sum(r["success"] for r in result)
    lo, hi = wilson(k, N)
    head_name = head_name_of(path)
    stem = output_stem(cfg, head_name)
    # the rollouts and GIFs first, the JSON last and naming the rollouts' hash: a run killed in between never
    # leaves a new summary beside old rollouts
    ends = np.cumsum([r["steps"] for r in result])
    cli.atomic_savez(stem + ".npz", action=np.concatenate(
        [data.unnormalize(run.done_act[i, :r["steps"]], stats["action"]).cpu().numpy() for i, r in enumerate(result)]),
        episode_ends=ends, success=np.array([r["success"] for r in result]))
    for i, fr in run.frames.items():
        data.write_gif(f"{stem}_ep{i}_{'success' if result[i]['success'] else 'fail'}.gif", fr)
    summary = {"config": asdict(cfg), "head": path, "head_hash": head_hash, "encoder_hash": ckpt["encoder_hash"],
               "rollouts_hash": cli.file_hash(stem + ".npz"), "head_config": ckpt["config"], "success_rate": k / N,
               "ci95": [lo, hi], "episodes": result, "seconds": getattr(run, "seconds", None),
               "query_ms_batched": 1000 * run.query_s / max(1, run.n_queries),
               "query_ms_per_episode": 1000 * run.query_s / max(1, run.episode_queries),
               "plan_change": variants.plan_change(run), "branch": variants.branch_record(cfg, run)}
    cli.atomic_write_bytes(stem + ".json", json.dumps(summary, indent=1).encode())
    if not quiet:
        print(f"{cfg.task} {head_name} B={cfg.samples} select={cfg.select} chunk={cfg.chunk}: success "
              f"{k}/{N} = {k / N:.0%} (95% CI {lo:.0%}-{hi:.0%}) | policy query {summary['query_ms_batched']:.1f} ms "
              f"per batched call ({summary['query_ms_per_episode']:.1f} ms per episode-query) -> {stem}.json")
    return summary


def main(cfg: Config):
    evaluate(cfg)


if __name__ == "__main__":
    cli.run_main(main, cli.parse_config(Config))
