"""Stage 3 of PTP: train the long-context diffusion head with Past-Token Prediction on cached embeddings.

Idea: a transformer denoiser reads To observation steps (frame embedding + proprio, subsampled every s steps)
and denoises H = To + F action tokens: the To-1 *past* actions (the PTP auxiliary target), the current
one and F future ones. At test time B candidates are drawn in one batch and the one whose past tokens
best match the actions really executed is kept (verify_select, called by infer.py). The noise schedule
and samplers are in diffusion.py, the optimisation loop (AdamW, EMA, resume, NaN guard) in train.py.

Reads   runs/<task>/demos.npz, runs/<task>/cache.npz (one embedding per frame, cache.py builds it);
        with --no-cache: runs/<task>/encoder.pt and the raw frames instead of the cache
Writes  runs/<task>/head_<name>.pt     name = h16_ptp_s0, h16_noptp_s0, h2_ptp_s0, h16_reg_ptp_s0, ...
        runs/<task>/head_<name>.resume.pt while training (every --save-every steps and on Ctrl-C; removed at the end)

    python head.py --history 16                    # full PTP: 6.5 min on 2 cores (4000 steps at batch 96,
                                                   # session 12), after 5 s building cache.npz when it is missing
    python head.py --history 16 --past-tokens 0    # no-PTP baseline
    python head.py --history 2                     # no-history baseline
    python head.py --history 16 --regression       # regression PTP baseline
    python head.py --history 16 --resume           # continue an interrupted run (ends bit-identical)

Letters: B batch (or candidates), N queries, To observation steps, s subsample stride, F future tokens,
H = To + F action tokens, A action dim, P proprio dim, E embedding dim, D transformer width.

One training sample (To = 4, s = 3, F = 16 drawn; the default is To = 16):

  time      t-9    t-6    t-3     t     t+1   t+2  ...  t+16
  obs       o      o      o      o                              memory tokens     (B, To, E+P)
  tokens    0      1      2      3      4     5    ...  19      action tokens     (B, H, A)
            |<-- past (To-1) -->| cur |<-------- future F ------->|
  loss      <- c most recent -->   1     1     1    ...   1      --past-tokens c (-1 all, 0 no-PTP)
  executed                       a[t] .. a[t+n_exec-1]           (infer.py)
  verify    tokens 0..To-2 vs the actions executed at t-9, t-6, t-3

Past tokens sit at the subsampled observation times, future tokens are dense steps. Before the episode
start: padding (observations repeat the first frame; those targets never count in the loss nor in
verification). After the episode end: "hold the last action" targets, which DO count (as in DP).

Notable choices
- The observation memory is computed ONCE per query (encode_obs) and shared by the B candidates and all
  denoising steps; only the diffusion-time token changes per step.
- Causal self-attention over action tokens, no memory mask (every action token sees every observation).
- DDIM with 10 steps at inference: 10x fewer network calls per query than DDPM's 100 stochastic steps (also
  available, same network), at the price of a coarser reverse process; DDIM maps the start noise
  deterministically, so the B candidates differ only through their start noise.
- A token the loss ignores (no-PTP past tokens, padding before the episode start) gets NO input, in training
  and sampling alike, and comes back as NaN: see the PITFALL in head_loss.
- lr 3e-3 for 4000 steps, not DP's 1e-4: at this CPU scale the learning rate decided whether the head learned fast.
- Embeddings are used at the encoder's scale; actions and proprio are min-max scaled to [-1, 1] with
  dataset stats stored in the checkpoint (NEVER recompute them at inference).
"""
import math
import os
import re
from dataclasses import asdict, dataclass, field, replace

import numpy as np
import torch
import torch.nn as nn

import cache
import cli
import data
import diffusion
import encoder
import train


@dataclass
class Config:
    # ---- data and the PTP timeline
    task: str = field(default="lh_aloha", metadata={"help": "task: reads and writes runs/<task>/"})
    runs: str = field(default="runs", metadata={"help": "folder holding every stage's artefacts"})
    history: int = field(default=16, metadata={"help": "To: observation steps (paper: 2, 4, 8, 16)"})
    subsample: int = field(default=3, metadata={"help": "s: control steps between two observation steps"})
    future: int = field(default=-1, metadata={"help": "F: future tokens (-1: paper's table, 14 at To=2, else 16)"})
    past_tokens: int = field(default=-1, metadata={"help": "c: supervise the c latest past tokens (-1 all, 0 no-PTP)"})
    regression: bool = field(default=False, metadata={"help": "regression baseline: MSE on actions, one pass"})
    no_cache: bool = field(default=False, metadata={"help": "run the frozen encoder on raw frames in the loop"})
    past_actions: bool = field(default=False, metadata={"help": "ablation (paper A.3): each past observation token "
                                                                 "also carries the action executed at its time"})
    # ---- model. Measured, idle box, To=16 (H=32, E+P=78), 2 threads / 1 thread: training samples/s at batch 128
    # (step only) | query latency for B=5 candidates x 10 DDIM steps:
    #   D=32  L=2 0.05M: 4150 / 2870 |  8 /  9 ms      D=96  L=3 0.54M: 1240 /  770 | 24 / 26 ms
    #   D=64  L=3 0.24M: 1850 / 1250 | 16 / 19 ms      D=128 L=3 0.95M:  880 /  490 | 28 / 42 ms
    #   D=64  L=4 0.31M: 1450 /  970 | 20 / 24 ms      (To=2, D=64 L=3: 3610 / 2490 | 12 / 15 ms)
    # D=64 L=3 learned NOTES' toy memory task in minutes; D=128 would fit only ~2.5k steps in 10 minutes.
    width: int = field(default=64, metadata={"help": "D: transformer width"})
    layers: int = field(default=3, metadata={"help": "transformer decoder blocks"})
    heads: int = field(default=4, metadata={"help": "attention heads"})
    # ---- optimisation. Step only, To=16, 1 idle thread (session 12): batch 128 124 ms, 96 94 ms, 64 74 ms. The whole
    # loop at batch 96: 4000 steps in 6.3-9.0 min on 1 thread beside another job, 6.5 alone on 2. To=2: ~2x faster.
    # Batch 96 against 128 on lh_square, 2 head seeds x 200 episodes each: 364/400 against 352/400 (64: 351/400),
    # with session 12's one-generator evaluation noise (+-8 episodes per 200-episode eval; README "Main table").
    steps: int = field(default=4000, metadata={"help": "optimiser steps"})
    batch_size: int = field(default=96, metadata={"help": "samples per step (128 until session 12; 96 costs a quarter less)"})
    lr: float = field(default=3e-3, metadata={"help": "peak AdamW learning rate"})
    weight_decay: float = field(default=1e-6, metadata={"help": "AdamW weight decay"})
    warmup: int = field(default=200, metadata={"help": "linear warm-up steps before the cosine decay"})
    ema_power: float = field(default=0.75, metadata={"help": "EMA decay = 1 - (1+step)^-power (DP's EMAModel)"})
    grad_clip: float = field(default=1.0, metadata={"help": "gradient-norm clip (guards the high lr against spikes)"})
    # ---- misc
    seed: int = field(default=0, metadata={"help": "seed for init, batches and diffusion noise"})
    device: str = field(default="cpu", metadata={"help": "cpu or cuda (falls back to cpu when absent)"})
    log_every: int = field(default=250, metadata={"help": "print a plain log line every N steps"})
    name: str = field(default="", metadata={"help": "checkpoint name (default: from the variant, e.g. h16_ptp_s0)"})
    save_every: int = field(default=1000, metadata={"help": "save a resumable state every N steps (0: only on Ctrl-C)"})
    resume: bool = field(default=False, metadata={"help": "continue the interrupted run from head_<name>.resume.pt"})


@dataclass
class HeadConfig:
    obs_dim: int = field(default=72, metadata={"help": "E+P: features of one observation step"})
    action_dim: int = field(default=8, metadata={"help": "A: action dim"})
    n_obs: int = field(default=16, metadata={"help": "To: observation tokens"})
    horizon: int = field(default=32, metadata={"help": "H = To + F: action tokens"})
    width: int = field(default=64, metadata={"help": "D: transformer width"})
    layers: int = field(default=3, metadata={"help": "decoder blocks"})
    heads: int = field(default=4, metadata={"help": "attention heads"})
    past_tokens: int = field(default=-1, metadata={"help": "c: supervised past tokens (-1: all To-1)"})
    regression: bool = field(default=False, metadata={"help": "predict actions in one pass instead of epsilon"})


# ----------------------------------------------------------------------------------------- DENOISER
def token_loss_mask(To, F, c):
    """(H,) float, 1 on supervised tokens: the c most recent past tokens (c < 0: all To-1), current, future."""
    c = To - 1 if c < 0 else c
    assert 0 <= c <= To - 1, f"past tokens c={c} must lie in [0, To-1={To - 1}]"
    mask = torch.zeros(To + F)
    mask[To - 1 - c:] = 1.0
    return mask


def sinusoidal(t, dim):  # transformer position encoding of the diffusion step, as in DP
    freqs = torch.exp(-math.log(10000) * torch.arange(dim // 2, device=t.device) / (dim // 2 - 1))  # (D/2,)
    angles = t.float()[:, None] * freqs[None]  # (B, D/2)
    return torch.cat([angles.sin(), angles.cos()], dim=-1)  # (B, D)


class Attention(nn.Module):
    def __init__(self, dim, heads):
        super().__init__()
        self.heads, self.q, self.kv = heads, nn.Linear(dim, dim), nn.Linear(dim, 2 * dim)
        self.proj = nn.Linear(dim, dim)

    def forward(self, x, context, causal):
        (B, T, D), S, h = x.shape, context.shape[1], self.heads
        q = self.q(x).view(B, T, h, D // h).transpose(1, 2)  # (B, h, T, D/h)
        k, v = self.kv(context).view(B, S, 2, h, D // h).permute(2, 0, 3, 1, 4)  # 2 x (B, h, S, D/h)
        y = nn.functional.scaled_dot_product_attention(q, k, v, is_causal=causal)  # (B, h, T, D/h)
        return self.proj(y.transpose(1, 2).reshape(B, T, D))  # (B, T, D)


class Block(nn.Module):
    """Pre-norm decoder block: causal self-attention, cross-attention to the memory, MLP."""

    def __init__(self, dim, heads):
        super().__init__()
        self.ln1, self.ln2, self.ln3 = nn.LayerNorm(dim), nn.LayerNorm(dim), nn.LayerNorm(dim)
        self.self_attn, self.cross_attn = Attention(dim, heads), Attention(dim, heads)
        self.mlp = nn.Sequential(nn.Linear(dim, 4 * dim), nn.GELU(), nn.Linear(4 * dim, dim))

    def forward(self, x, memory):
        h = self.ln1(x)
        x = x + self.self_attn(h, h, causal=True)  # token j only sees tokens <= j
        x = x + self.cross_attn(self.ln2(x), memory, causal=False)  # every token sees every memory token
        return x + self.mlp(self.ln3(x))


class Denoiser(nn.Module):
    """DP-style TransformerForDiffusion: H noisy action tokens -> epsilon (or actions for --regression)."""

    def __init__(self, cfg: HeadConfig):
        super().__init__()
        self.cfg, D = cfg, cfg.width
        self.act_in, self.act_pos = nn.Linear(cfg.action_dim, D), nn.Parameter(0.02 * torch.randn(1, cfg.horizon, D))
        self.obs_in, self.obs_pos = nn.Linear(cfg.obs_dim, D), nn.Parameter(0.02 * torch.randn(1, cfg.n_obs, D))
        self.time_mlp = nn.Sequential(nn.Linear(D, 4 * D), nn.Mish(), nn.Linear(4 * D, D))
        self.blocks = nn.ModuleList(Block(D, cfg.heads) for _ in range(cfg.layers))
        self.ln_out, self.out = nn.LayerNorm(D), nn.Linear(D, cfg.action_dim)
        mask = token_loss_mask(cfg.n_obs, cfg.horizon - cfg.n_obs, cfg.past_tokens)  # (H,)
        self.register_buffer("supervised", mask, persistent=False)

    def encode_obs(self, obs):
        """obs (B, To, E+P) -> the observation part of the memory (B, To, D); once per policy query."""
        return self.obs_in(obs) + self.obs_pos

    def forward(self, noisy, t, obs_memory):
        """noisy (B, H, A), t (B,) diffusion step, obs_memory (B, To, D) -> (B, H, A)."""
        time_tok = self.time_mlp(sinusoidal(t, self.cfg.width))[:, None]  # (B, 1, D)
        memory = torch.cat([time_tok, obs_memory], dim=1)  # (B, 1+To, D)
        x = self.act_in(noisy) + self.act_pos  # (B, H, D)
        for block in self.blocks:
            x = block(x, memory)
        return self.out(self.ln_out(x))  # (B, H, A)


# ------------------------------------------------------------------------------- ALGO LOGIC: PTP
def head_loss(model, sched, obs, act, pad_before, generator):
    """Masked MSE, mean over valid entries. obs (B,To,E+P), act (B,H,A) in [-1,1], pad_before (B,H) bool.
    Weights = token mask * (not padded before the episode start); hold-last-action targets DO count."""
    B, t_dev = act.shape[0], generator.device
    weight = model.supervised * ~pad_before  # (B, H): supervised tokens inside the episode
    memory = model.encode_obs(obs)  # (B, To, D)
    if model.cfg.regression:  # zero action tokens at t = 0 act as learned queries; target = the actions
        pred, target = model(torch.zeros_like(act), torch.zeros(B, dtype=torch.long, device=act.device), memory), act
    else:
        eps = torch.randn(act.shape, generator=generator, device=t_dev)  # (B, H, A)
        t = torch.randint(0, sched.T, (B,), generator=generator, device=t_dev)  # (B,)
        # PITFALL: a token the loss ignores gets NO input (zeros), here and in sample_actions. Otherwise training
        # feeds it the noised TRUE action (a no-PTP past token, a padded one), which causal attention hands on
        # to the future tokens, while sampling feeds it the model's own untrained output: a train/test gap.
        pred, target = model(sched.add_noise(act, eps, t) * weight[..., None], t, memory), eps
    err = ((pred - target) ** 2).mean(-1)  # (B, H)
    return (err * weight).sum() / weight.sum()


@torch.no_grad()
def sample_actions(model, sched, obs, n_samples, generator, method="ddim", steps=10, noise=None,
                   past_valid=None):
    """obs (N, To, E+P) -> candidates (N, B, H, A), all N*B in ONE batched denoising loop. past_valid
    (N, To-1) bool, False before the episode start (None: all valid). Tokens without a loss in training
    (no-PTP past tokens, padded ones) get no input, as in training, and come back as NaN. generator: one
    torch.Generator, or a list of N (query n's B candidates then draw from generator n only)."""
    N, B, H, A, To = obs.shape[0], n_samples, model.cfg.horizon, model.cfg.action_dim, model.cfg.n_obs
    keep = model.supervised.expand(N, H).clone()  # (N, H): the tokens head_loss gives an input and a loss
    if past_valid is not None:
        keep[:, :To - 1] *= past_valid
    memory = model.encode_obs(obs)  # (N, To, D): once per query, not per candidate nor per step
    if model.cfg.regression:  # deterministic: one pass, the B "candidates" are copies
        t0 = torch.zeros(N, dtype=torch.long, device=obs.device)
        x = model(torch.zeros(N, H, A, device=obs.device), t0, memory).clamp(-1, 1)[:, None].expand(N, B, H, A)
    else:
        memory = memory.repeat_interleave(B, dim=0)  # (N*B, To, D), the B candidates of a query side by side
        keep_b = keep.repeat_interleave(B, dim=0)[..., None]  # (N*B, H, 1)
        denoise = lambda x, t: model(x * keep_b, t, memory)  # (N*B, H, A)
        x = sched.sample(denoise, (N * B, H, A), generator, method, steps, noise)
    return x.view(N, B, H, A).masked_fill(keep[:, None, :, None] == 0, float("nan"))  # (N, B, H, A)


def verify_select(candidates, executed_past, past_valid):
    """PTP self-verification (paper eq. 3): argmin over B of sum over valid past positions of
    ||a_hat_tau - a_tau||^2 (normalised actions). candidates (N,B,H,A), executed_past (N,To-1,A) at the
    subsampled past times, past_valid (N,To-1) bool (False before the episode start) -> index (N,).
    NaN candidate tokens (never trained: no-PTP) are skipped too, so no-PTP always keeps candidate 0."""
    k = executed_past.shape[1]  # To-1 past tokens
    past = candidates[:, :, :k]  # (N, B, To-1, A)
    valid = past_valid[:, None] & past.isfinite().all(-1)  # (N, B, To-1)
    err = ((past - executed_past[:, None]) ** 2).sum(-1)  # (N, B, To-1)
    err = torch.where(valid, err, torch.zeros_like(err))  # where, not *: padding may hold NaN
    return err.sum(-1).argmin(dim=1)  # (N,); no valid past -> all ties -> candidate 0 (argmin takes the first)


# -------------------------------------------------------------------------------- STAGE 3: THE COMMAND
def with_past_actions(obs, past_act, past_valid):
    """Paper A.3: append to each observation token the action executed at its time. obs (B, To, E+P),
    past_act (B, To-1, A) at the past frame times, past_valid (B, To-1) -> (B, To, E+P+A). The current
    slot gets zeros (its action is what the policy is about to choose), and so do slots before the start."""
    past = past_act * past_valid[..., None]
    return torch.cat([obs, torch.cat([past, torch.zeros_like(past[:, :1])], dim=1)], dim=-1)


def variant_name(cfg):  # h16_ptp_s0, h16_noptp_s0, h16_reg_ptp_c8_s0, h16_ptp_s0_nocache, ...
    To, c = cfg.history, cfg.past_tokens
    kind = "noptp" if c == 0 else "ptp" if c == To - 1 else f"ptp_c{c}"
    extra = "" if cfg.subsample == Config.subsample else f"_st{cfg.subsample}"
    extra += "" if cfg.future == data.FUTURE_TOKENS.get(To) else f"_f{cfg.future}"
    extra += "_pa" if getattr(cfg, "past_actions", False) else ""
    return f"h{To}_{'reg_' if cfg.regression else ''}{kind}{extra}_s{cfg.seed}{'_nocache' if cfg.no_cache else ''}"


def load_head(path, device="cpu", make_cmd="python head.py --task <task> ..."):
    """Rebuild the head from its checkpoint -> (EMA model in eval mode, schedule, checkpoint dict)."""
    ckpt = cli.load_torch(path, "head checkpoint", make_cmd, keys=("config", "model_config", "model"))
    model = Denoiser(HeadConfig(**ckpt["model_config"])).to(device)
    model.load_state_dict(ckpt["model"])
    return model.eval(), diffusion.DiffusionSchedule(), ckpt


def check_config(cfg):
    """Every flag, before anything is read or written (cli.check_range: one-line errors)."""
    To = cfg.history
    if To < 2:
        raise cli.UserError(f"--history must be >= 2 (got {To}): PTP needs at least one past step")
    if cfg.future < 0 and To not in data.FUTURE_TOKENS:
        raise cli.UserError(f"--history {To} is not in the paper's table {sorted(data.FUTURE_TOKENS)}; give --future")
    cli.check_range("--future", cfg.future, -1)
    cli.check_range("--past-tokens", cfg.past_tokens, -1, To - 1)
    for flag in ("subsample", "steps", "batch_size", "width", "layers", "heads", "log_every"):
        cli.check_range("--" + flag.replace("_", "-"), getattr(cfg, flag), 1)
    if cfg.width % cfg.heads:
        raise cli.UserError(f"--width {cfg.width} must be a multiple of --heads {cfg.heads}")
    cli.check_range("--lr", cfg.lr, 1e-8, 1.0)
    cli.check_range("--grad-clip", cfg.grad_clip, 1e-8)
    cli.check_range("--ema-power", cfg.ema_power, 1e-3, 1.0)
    for flag in ("weight_decay", "warmup", "save_every", "seed"):
        cli.check_range("--" + flag.replace("_", "-"), getattr(cfg, flag), 0)
    if cfg.name and not re.fullmatch(r"[A-Za-z0-9][A-Za-z0-9_.-]*", cfg.name):
        raise cli.UserError(f"--name {cfg.name!r}: use letters, digits, '_', '-' and '.' only (it names a file)")


def main(cfg):
    check_config(cfg)
    To = cfg.history
    F = cfg.future if cfg.future >= 0 else data.FUTURE_TOKENS[To]
    c = To - 1 if cfg.past_tokens < 0 else cfg.past_tokens
    device = cli.pick_device(cfg.device)
    cfg = replace(cfg, future=F, past_tokens=c, device=device)  # the checkpoint stores resolved values
    task_dir, name = data.task_dir(cfg.runs, cfg.task), cfg.name or variant_name(cfg)
    cfg = replace(cfg, name=name)  # infer.py checks a head file's name against this
    demos = data.load_demos(data.demos_path(cfg.runs, cfg.task), images=cfg.no_cache, task=cfg.task)
    data.check_window(To, cfg.subsample, demos["episode_ends"], "lower --subsample or --history")
    cli.check_writable(task_dir)  # now, not after the training
    # (N, A), (N, P) in [-1, 1]; window indices and masks (N, To) / (N, H), one sample per frame
    actions, proprio, win, stats = data.training_tensors(demos, To, cfg.subsample, F, device)
    if cfg.no_cache:  # the frozen encoder in the loop: the cache's inputs, recomputed for every batch
        enc_path = os.path.join(task_dir, "encoder.pt")
        enc, _ = encoder.load_encoder(enc_path, device, cfg.task, demos_hash=demos["hash"])
        images, cache_hash, src_hash = torch.from_numpy(demos["image"]), None, cli.file_hash(enc_path)

        @torch.no_grad()
        def obs_fn(oi):  # oi (B, To)
            emb = enc(images[oi.flatten().cpu()].to(device)).view(*oi.shape, -1)  # (B, To, E)
            return torch.cat([emb, proprio[oi]], dim=-1)  # (B, To, E+P)
        obs_dim = obs_fn(torch.zeros(1, 1, dtype=torch.long, device=device)).shape[-1]
    else:
        cache_path = cache.ensure_cache(cfg.runs, cfg.task, device)  # (re)built if missing or stale
        with np.load(cache_path) as z:
            emb, cache_hash, src_hash = torch.from_numpy(z["emb"]), cli.file_hash(cache_path), str(z["encoder_hash"])
        feats = torch.cat([emb.float().to(device), proprio], dim=-1)  # (N, E+P): one row per demo frame
        obs_fn, obs_dim = (lambda oi: feats[oi]), feats.shape[1]  # (B, To) -> (B, To, E+P)
    if cfg.past_actions:  # oi[:, -1] is the sample's own frame, so obs_pad[oi[:, -1]] is its padding
        frames_fn, obs_dim = obs_fn, obs_dim + actions.shape[1]
        obs_fn = lambda oi: with_past_actions(frames_fn(oi), actions[oi[:, :-1]], ~win["obs_pad"][oi[:, -1], :-1])

    mcfg = HeadConfig(obs_dim, actions.shape[1], To, To + F, cfg.width, cfg.layers, cfg.heads, c, cfg.regression)
    torch.manual_seed(cfg.seed)
    model, sched = Denoiser(mcfg).to(device), diffusion.DiffusionSchedule()
    n_params = sum(p.numel() for p in model.parameters())
    print(f"head {name}: {len(win['obs_idx'])} samples, {len(demos['episode_ends'])} episodes | To={To} "
          f"s={cfg.subsample} F={F} H={To + F} c={c} | {n_params / 1e6:.2f}M params | action targets: "
          f"{win['act_pad_after'].float().mean():.1%} hold-last-action (kept), "
          f"{win['act_pad_before'].float().mean():.1%} before the start (masked)")
    path = os.path.join(task_dir, f"head_{name}.pt")
    resume_path = train.resume_path_of(path)
    hashes = {"cache_hash": cache_hash, "encoder_hash": src_hash, "demos_hash": demos["hash"]}
    ema, curve, seconds = train.fit(cfg, model, sched, head_loss, obs_fn, actions, win, resume_path,
                                    {**asdict(cfg), **hashes})
    train.save_final({"config": asdict(cfg), "model_config": asdict(mcfg), "model": ema.state_dict(), "stats": stats,
                **hashes, "step": cfg.steps, "curve": curve, "train_seconds": seconds}, path, resume_path)
    print(f"done {name}: {cfg.steps} steps in {seconds:.0f} s ({seconds / 60:.1f} min), "
          f"final loss {curve[-1][1]:.4f} -> {path}")


if __name__ == "__main__":
    cli.run_main(main, cli.parse_config(Config, description=__doc__.split("\n")[0]))
