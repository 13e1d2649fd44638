"""Stage 3 of PTP: train the long-context diffusion head with Past-Token Prediction on cached embeddings.

A transformer denoiser reads To observation steps (frame embedding + proprio, subsampled every s steps)
and denoises H = To + F action tokens: the To-1 *past* actions (the PTP auxiliary target), the current
one and F future ones. At test time B candidates are drawn in one batch and the one whose past tokens
best match the actions really executed is kept (verify_select, called by infer.py).

Reads   runs/<task>/demos.npz, runs/<task>/cache.npz (one embedding per frame, cache.py builds it);
        with --no-cache: runs/<task>/encoder.pt and the raw frames instead of the cache
Writes  runs/<task>/head_<name>.pt     name = h16_ptp_s0, h16_noptp_s0, h2_ptp_s0, h16_reg_ptp_s0, ...
        runs/<task>/head_<name>.resume.pt while training (every --save-every steps and on Ctrl-C; removed at the end)

    python head.py --history 16                    # full PTP, ~8 min on 2 idle CPU cores (6000 steps)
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
- lr 1e-3, not DP's 1e-4: at this CPU scale the learning rate decided whether the head learned in minutes.
- Embeddings are used at the encoder's scale; actions and proprio are min-max scaled to [-1, 1] with
  dataset stats stored in the checkpoint (NEVER recompute them at inference).
"""
import copy
import math
import os
import re
import signal
import threading
import time
from dataclasses import asdict, dataclass, field, replace

import numpy as np
import torch
import torch.nn as nn
from tqdm import tqdm

import cache
import data
import encoder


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
    # ---- model. Measured, idle box, To=16 (H=32, E+P=78), 2 threads / 1 thread: training samples/s at batch 128
    # (step only) | query latency for B=5 candidates x 10 DDIM steps:
    #   D=32  L=2 0.05M: 4150 / 2870 |  8 /  9 ms      D=96  L=3 0.54M: 1240 /  770 | 24 / 26 ms
    #   D=64  L=3 0.24M: 1850 / 1250 | 16 / 19 ms      D=128 L=3 0.95M:  880 /  490 | 28 / 42 ms
    #   D=64  L=4 0.31M: 1450 /  970 | 20 / 24 ms      (To=2, D=64 L=3: 3610 / 2490 | 12 / 15 ms)
    # D=64 L=3 learned NOTES' toy memory task in minutes; D=128 would fit only ~2.5k steps in 10 minutes.
    width: int = field(default=64, metadata={"help": "D: transformer width"})
    layers: int = field(default=3, metadata={"help": "transformer decoder blocks"})
    heads: int = field(default=4, metadata={"help": "attention heads"})
    # ---- optimisation. The whole loop (batches, EMA) runs ~8.3 steps/s at To=16 on 1 thread, ~12 on 2 threads:
    # 6000 steps ~ 8 minutes on 2 idle cores (To=2: about twice as fast).
    steps: int = field(default=6000, metadata={"help": "optimiser steps"})
    batch_size: int = field(default=128, metadata={"help": "samples per step"})
    lr: float = field(default=1e-3, metadata={"help": "peak AdamW learning rate"})
    weight_decay: float = field(default=1e-6, metadata={"help": "AdamW weight decay"})
    warmup: int = field(default=200, metadata={"help": "linear warm-up steps before the cosine decay"})
    ema_power: float = field(default=0.75, metadata={"help": "EMA decay = 1 - (1+step)^-power (DP's EMAModel)"})
    grad_clip: float = field(default=1.0, metadata={"help": "gradient-norm clip (guards lr 1e-3 against spikes)"})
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


# ---------------------------------------------------------------------------------------- DIFFUSION
class DiffusionSchedule:
    """DDPM (Ho et al. 2020) with cosine betas (Nichol & Dhariwal 2021), epsilon prediction, clip to [-1, 1].

    Same numbers as diffusers' DDPMScheduler(100, "squaredcos_cap_v2", variance "fixed_small",
    clip_sample=True) and DDIMScheduler(eta=0, set_alpha_to_one=True); only DDIM's step spacing differs."""

    def __init__(self, n_steps=100):
        self.T = n_steps
        abar_fn = lambda u: math.cos((u + 0.008) / 1.008 * math.pi / 2) ** 2  # Nichol & Dhariwal eq. 17
        self.betas = torch.tensor([min(1 - abar_fn((i + 1) / n_steps) / abar_fn(i / n_steps), 0.999)
                                   for i in range(n_steps)], dtype=torch.float64)  # their eq. 18, capped at 0.999
        self.abar = torch.cumprod(1 - self.betas, 0)  # alpha-bar_t = prod_{i<=t} (1 - beta_i)

    def add_noise(self, x0, eps, t):
        """q(x_t | x_0) = N(sqrt(abar_t) x_0, (1 - abar_t) I)  (DDPM eq. 4); t (B,) long."""
        a = self.abar[t.cpu()].to(x0).view(-1, *[1] * (x0.dim() - 1))  # (B, 1, 1)
        return a.sqrt() * x0 + (1 - a).sqrt() * eps

    def predict_x0(self, x, eps, t):
        a = float(self.abar[t])  # invert eq. 4 for x_0, then clip: actions live in [-1, 1]
        return ((x - (1 - a) ** 0.5 * eps) / a ** 0.5).clamp(-1, 1)

    def ddpm_step(self, x, eps, t, generator):
        """x_t -> x_{t-1} ~ q(x_{t-1} | x_t, x0_hat): posterior mean and variance of DDPM eqs. 6-7."""
        a, a_prev = float(self.abar[t]), float(self.abar[t - 1]) if t > 0 else 1.0
        beta = 1 - a / a_prev
        mean = (a_prev ** 0.5 * beta / (1 - a)) * self.predict_x0(x, eps, t) \
            + ((1 - beta) ** 0.5 * (1 - a_prev) / (1 - a)) * x  # eq. 7's mu-tilde with x0_hat in place of x_0
        if t == 0:
            return mean
        var = max((1 - a_prev) / (1 - a) * beta, 1e-20)  # beta-tilde_t ("fixed_small")
        return mean + var ** 0.5 * torch.randn(x.shape, generator=generator, device=generator.device)

    def ddim_step(self, x, eps, t, t_prev):
        """DDIM eq. 12 with sigma = 0: x_prev = sqrt(abar_prev) x0_hat + sqrt(1 - abar_prev) eps."""
        a_prev = float(self.abar[t_prev]) if t_prev >= 0 else 1.0
        return a_prev ** 0.5 * self.predict_x0(x, eps, t) + (1 - a_prev) ** 0.5 * eps

    def sample(self, denoise_fn, shape, generator, method="ddim", steps=10, noise=None):
        """Reverse process from x_T ~ N(0, I). denoise_fn(x (B,...), t (B,)) -> eps. The generator lives on
        the model's device and draws every random number (the start noise unless `noise` is given)."""
        x = noise if noise is not None else torch.randn(shape, generator=generator, device=generator.device)
        t_of = lambda t: torch.full((shape[0],), t, dtype=torch.long, device=x.device)  # (B,)
        if method == "ddpm":  # all T steps, stochastic
            for t in range(self.T - 1, -1, -1):
                x = self.ddpm_step(x, denoise_fn(x, t_of(t)), t, generator)
            return x
        # DDIM: evenly spaced from T-1 down to 0 ("trailing"-like, so the first step sees the pure noise level
        # training saw at t = T-1; diffusers' default "leading" spacing would start at t = 90 for 10 steps)
        ts = torch.linspace(self.T - 1, 0, steps).round().long().tolist()  # [99, 88, ..., 11, 0]
        for t, t_prev in zip(ts, ts[1:] + [-1]):
            x = self.ddim_step(x, denoise_fn(x, t_of(t)), t, t_prev)
        return x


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
    (no-PTP past tokens, padded ones) get no input, as in training, and come back as NaN."""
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


# -------------------------------------------------------------------------------------- TRAINING
def train(cfg, model, sched, obs_fn, actions, win, resume_path=None, run_config=None, generators=None):
    """AdamW + warm-up/cosine lr + EMA. obs_fn(obs_idx (B,To)) -> (B,To,E+P); actions (N,A) in [-1,1];
    win: data.window_indices as tensors. Returns (ema model, curve [(step, mean loss, seconds)], seconds).

    Faults (encoder.py trains through here too): a NaN/inf loss or gradient stops training BEFORE the step is
    applied, and nothing is saved, so an older checkpoint stays as it was. With resume_path, the whole training
    state is saved there every cfg.save_every steps and on Ctrl-C / SIGTERM, and cfg.resume restores it: model,
    EMA, AdamW, lr schedule, the batch RNG, the noise generator and `generators` (e.g. the encoder's crops),
    so a resumed run ends BIT-IDENTICAL to an uninterrupted one. run_config (default: cfg, plus whatever
    the caller adds, e.g. input hashes) must equal the saved one for a resume."""
    rng = np.random.default_rng(cfg.seed)  # which samples make each batch
    gen = torch.Generator(actions.device).manual_seed(cfg.seed)  # diffusion noise and steps
    gens = {"noise": gen, **(generators or {})}
    ema = copy.deepcopy(model).requires_grad_(False)
    opt = torch.optim.AdamW(model.parameters(), lr=cfg.lr, betas=(0.9, 0.95), weight_decay=cfg.weight_decay)
    warm = max(1, min(cfg.warmup, cfg.steps // 10))
    cosine = lambda s: 0.5 * (1 + math.cos(math.pi * (s - warm) / max(1, cfg.steps - warm)))
    lr_sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: (s + 1) / warm if s < warm else cosine(s))
    run_config = run_config or asdict(cfg)
    n, start, curve, running, spent = win["obs_idx"].shape[0], 0, [], 0.0, 0.0
    if resume_path and cfg.resume:
        st = load_resume(resume_path, run_config)
        for obj, key in ((model, "model"), (ema, "ema"), (opt, "opt"), (lr_sched, "lr_sched")):
            obj.load_state_dict(st[key])
        rng.bit_generator.state = st["batch_rng"]
        for k, g in gens.items():
            g.set_state(st["generators"][k])
        start, curve, running, spent = st["step"], [tuple(c) for c in st["curve"]], st["running"], st["seconds"]
        print(f"resuming at step {start} of {cfg.steps} from {resume_path}")
    elif resume_path and os.path.exists(resume_path):  # never silently overwrite an interrupted run's progress
        raise data.UserError(f"{resume_path} holds an interrupted run: add --resume to continue it, or delete it "
                             f"to start over")

    def save_resume(done):  # the state after `done` complete steps: all a resume needs to continue identically
        data.atomic_save({"config": run_config, "step": done, "model": model.state_dict(), "ema": ema.state_dict(),
                          "opt": opt.state_dict(), "lr_sched": lr_sched.state_dict(),
                          "batch_rng": rng.bit_generator.state, "curve": curve, "running": running,
                          "generators": {k: g.get_state() for k, g in gens.items()},
                          "seconds": time.time() - t0}, resume_path)

    t0 = time.time() - spent
    bar = tqdm(range(start, cfg.steps), initial=start, total=cfg.steps, desc=f"head To={model.cfg.n_obs}",
               mininterval=1.0)
    with deferred_interrupt(enabled=resume_path is not None) as stop:
        for step in bar:
            idx = torch.from_numpy(rng.integers(0, n, cfg.batch_size)).to(actions.device)  # (B,)
            obs = obs_fn(win["obs_idx"][idx])  # (B, To, E+P)
            act = actions[win["act_idx"][idx]]  # (B, H, A)
            loss = head_loss(model, sched, obs, act, win["act_pad_before"][idx], gen)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            loss_value, grad_norm = loss.item(), float(nn.utils.clip_grad_norm_(model.parameters(), cfg.grad_clip))
            if not math.isfinite(loss_value + grad_norm):  # checked before opt.step: the weights are still good
                bar.close()
                kept = f" (then delete {resume_path}, the state at an earlier step)" \
                    if resume_path and os.path.exists(resume_path) else ""
                raise data.UserError(f"training diverged at step {step + 1} (loss {loss_value}, gradient norm "
                                     f"{grad_norm}); stopped without saving, earlier checkpoints are untouched; "
                                     f"try a lower --lr{kept}")
            opt.step()
            lr_sched.step()
            with torch.no_grad():  # EMA with DP's warm-up: early on the average follows the raw weights closely
                decay = min(1 - (1 + step) ** -cfg.ema_power, 0.9999)
                for p_ema, p in zip(ema.parameters(), model.parameters()):
                    p_ema.lerp_(p, 1 - decay)
            running += loss_value
            bar.set_postfix(loss=f"{loss_value:.4f}", refresh=False)
            if (step + 1) % cfg.log_every == 0 or step + 1 == cfg.steps:
                k = (step % cfg.log_every) + 1  # steps since the last log line
                curve.append((step + 1, running / k, time.time() - t0))
                tqdm.write(f"step {step + 1:6d} | loss {running / k:.4f} | lr {lr_sched.get_last_lr()[0]:.2e} "
                           f"| {curve[-1][2]:.0f} s")
                running = 0.0
            if stop or (resume_path and cfg.save_every and (step + 1) % cfg.save_every == 0 and step + 1 < cfg.steps):
                save_resume(step + 1)  # periodic: a SIGKILL loses at most save_every steps
            if stop:
                bar.close()
                raise data.Interrupted(f"interrupted at step {step + 1} of {cfg.steps}; the training state is in "
                                       f"{resume_path}: rerun the same command with --resume to continue")
    return ema, curve, time.time() - t0


class deferred_interrupt:
    """Ctrl-C / SIGTERM only set a flag, read between two steps, so the saved state is never half a step.
    A second Ctrl-C stops at once (the last periodic save remains). Signals can only be caught in the main
    thread; elsewhere, or when disabled, Ctrl-C behaves as usual."""

    def __init__(self, enabled=True):
        self.enabled, self.hits, self.old = enabled and threading.current_thread() is threading.main_thread(), [], {}

    def handler(self, signum, frame):
        if self.hits:
            raise KeyboardInterrupt
        self.hits.append(signum)
        tqdm.write("interrupt: saving a resumable state after this step (Ctrl-C again to quit at once)")

    def __enter__(self):
        if self.enabled:
            self.old = {s: signal.signal(s, self.handler) for s in (signal.SIGINT, signal.SIGTERM)}
        return self.hits  # a list: empty (falsy) until a signal arrives

    def __exit__(self, *exc):
        for s, h in self.old.items():
            signal.signal(s, h)


def load_resume(path, run_config):
    """The saved training state, refused when it was made with other settings or inputs."""
    if not os.path.exists(path):
        raise data.UserError(f"--resume: there is no interrupted run to continue ({path} not found); "
                             f"drop --resume to start afresh")
    st = data.load_torch(path, "resumable training state", f"rm {path} && the same command without --resume",
                         keys=("config", "step", "model", "ema", "opt", "lr_sched", "batch_rng", "generators"))
    ignore = {"resume", "save_every"}  # may differ between the two runs without changing a single weight
    old = st["config"]
    diff = [f"{k}: {old.get(k)} then, {run_config.get(k)} now"
            for k in sorted(set(old) | set(run_config)) if k not in ignore and old.get(k) != run_config.get(k)]
    if diff:
        raise data.UserError(f"{path} was made with other settings or inputs ({'; '.join(diff)}); rerun with the "
                             f"original flags, or delete it to start over")
    return st


def save_final(ckpt, path, resume_path):
    """Write the finished checkpoint, then drop the resumable state it supersedes (in that order)."""
    data.atomic_save(ckpt, path)
    if os.path.exists(resume_path):
        os.remove(resume_path)


def variant_name(cfg):  # h16_ptp_s0, h16_noptp_s0, h16_reg_ptp_c8_s0, h16_ptp_s0_nocache, ...
    To, c = cfg.history, cfg.past_tokens
    kind = "noptp" if c == 0 else "ptp" if c == To - 1 else f"ptp_c{c}"
    extra = "" if cfg.subsample == Config.subsample else f"_st{cfg.subsample}"
    extra += "" if cfg.future == data.FUTURE_TOKENS.get(To) else f"_f{cfg.future}"
    return f"h{To}_{'reg_' if cfg.regression else ''}{kind}{extra}_s{cfg.seed}{'_nocache' if cfg.no_cache else ''}"


def load_head(path, device="cpu", make_cmd="python head.py --task <task> ..."):
    """Rebuild the head from its checkpoint -> (EMA model in eval mode, schedule, checkpoint dict)."""
    ckpt = data.load_torch(path, "head checkpoint", make_cmd, keys=("config", "model_config", "model"))
    model = Denoiser(HeadConfig(**ckpt["model_config"])).to(device)
    model.load_state_dict(ckpt["model"])
    return model.eval(), DiffusionSchedule(), ckpt


def check_config(cfg):
    """Every flag, before anything is read or written (data.check_range: one-line errors)."""
    To = cfg.history
    if To < 2:
        raise data.UserError(f"--history must be >= 2 (got {To}): PTP needs at least one past step")
    if cfg.future < 0 and To not in data.FUTURE_TOKENS:
        raise data.UserError(f"--history {To} is not in the paper's table {sorted(data.FUTURE_TOKENS)}; give --future")
    data.check_range("--future", cfg.future, -1)
    data.check_range("--past-tokens", cfg.past_tokens, -1, To - 1)
    for flag in ("subsample", "steps", "batch_size", "width", "layers", "heads", "log_every"):
        data.check_range("--" + flag.replace("_", "-"), getattr(cfg, flag), 1)
    if cfg.width % cfg.heads:
        raise data.UserError(f"--width {cfg.width} must be a multiple of --heads {cfg.heads}")
    data.check_range("--lr", cfg.lr, 1e-8, 1.0)
    data.check_range("--grad-clip", cfg.grad_clip, 1e-8)
    data.check_range("--ema-power", cfg.ema_power, 1e-3, 1.0)
    for flag in ("weight_decay", "warmup", "save_every", "seed"):
        data.check_range("--" + flag.replace("_", "-"), getattr(cfg, flag), 0)
    if cfg.name and not re.fullmatch(r"[A-Za-z0-9][A-Za-z0-9_.-]*", cfg.name):
        raise data.UserError(f"--name {cfg.name!r}: use letters, digits, '_', '-' and '.' only (it names a file)")


def main(cfg):
    check_config(cfg)
    To = cfg.history
    F = cfg.future if cfg.future >= 0 else data.FUTURE_TOKENS[To]
    c = To - 1 if cfg.past_tokens < 0 else cfg.past_tokens
    device = data.pick_device(cfg.device)
    cfg = replace(cfg, future=F, past_tokens=c, device=device)  # the checkpoint stores resolved values
    task_dir, name = data.task_dir(cfg.runs, cfg.task), cfg.name or variant_name(cfg)
    cfg = replace(cfg, name=name)  # infer.py checks a head file's name against this
    demos = data.load_demos(data.demos_path(cfg.runs, cfg.task), images=cfg.no_cache, task=cfg.task)
    data.check_window(To, cfg.subsample, demos["episode_ends"], "lower --subsample or --history")
    data.check_writable(task_dir)  # now, not after the training
    # (N, A), (N, P) in [-1, 1]; window indices and masks (N, To) / (N, H), one sample per frame
    actions, proprio, win, stats = data.training_tensors(demos, To, cfg.subsample, F, device)
    if cfg.no_cache:  # the frozen encoder in the loop: the cache's inputs, recomputed for every batch
        enc_path = os.path.join(task_dir, "encoder.pt")
        enc, _ = encoder.load_encoder(enc_path, device, cfg.task, demos_hash=demos["hash"])
        images, cache_hash, src_hash = torch.from_numpy(demos["image"]), None, data.file_hash(enc_path)

        @torch.no_grad()
        def obs_fn(oi):  # oi (B, To)
            emb = enc(images[oi.flatten().cpu()].to(device)).view(*oi.shape, -1)  # (B, To, E)
            return torch.cat([emb, proprio[oi]], dim=-1)  # (B, To, E+P)
        obs_dim = obs_fn(torch.zeros(1, 1, dtype=torch.long, device=device)).shape[-1]
    else:
        cache_path = cache.ensure_cache(cfg.runs, cfg.task, device)  # (re)built if missing or stale
        with np.load(cache_path) as z:
            emb, cache_hash, src_hash = torch.from_numpy(z["emb"]), data.file_hash(cache_path), str(z["encoder_hash"])
        feats = torch.cat([emb.float().to(device), proprio], dim=-1)  # (N, E+P): one row per demo frame
        obs_fn, obs_dim = (lambda oi: feats[oi]), feats.shape[1]  # (B, To) -> (B, To, E+P)

    mcfg = HeadConfig(obs_dim, actions.shape[1], To, To + F, cfg.width, cfg.layers, cfg.heads, c, cfg.regression)
    torch.manual_seed(cfg.seed)
    model, sched = Denoiser(mcfg).to(device), DiffusionSchedule()
    n_params = sum(p.numel() for p in model.parameters())
    print(f"head {name}: {len(win['obs_idx'])} samples, {len(demos['episode_ends'])} episodes | To={To} "
          f"s={cfg.subsample} F={F} H={To + F} c={c} | {n_params / 1e6:.2f}M params | action targets: "
          f"{win['act_pad_after'].float().mean():.1%} hold-last-action (kept), "
          f"{win['act_pad_before'].float().mean():.1%} before the start (masked)")
    path = os.path.join(task_dir, f"head_{name}.pt")
    resume_path = path[:-len(".pt")] + ".resume.pt"
    hashes = {"cache_hash": cache_hash, "encoder_hash": src_hash, "demos_hash": demos["hash"]}
    ema, curve, seconds = train(cfg, model, sched, obs_fn, actions, win, resume_path, {**asdict(cfg), **hashes})
    save_final({"config": asdict(cfg), "model_config": asdict(mcfg), "model": ema.state_dict(), "stats": stats,
                **hashes, "step": cfg.steps, "curve": curve, "train_seconds": seconds}, path, resume_path)
    print(f"done {name}: {cfg.steps} steps in {seconds:.0f} s ({seconds / 60:.1f} min), "
          f"final loss {curve[-1][1]:.4f} -> {path}")


if __name__ == "__main__":
    data.run_main(main, data.parse_config(Config, description=__doc__.split("\n")[0]))
