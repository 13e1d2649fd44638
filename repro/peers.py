"""What a user who knows the field would reach for instead of our hand-written parts, for the bench
(python -m repro.bench, section "peers") and its tests:

- TFDPeer: Diffusion Policy's TransformerForDiffusion layout (obs as cross-attention condition, time as
  the first memory token, causal self-attention, the same memory mask), built from torch's
  nn.TransformerDecoder as that code builds it. Same width, layers, heads and tokens as our Denoiser.
- diffusers' DDPMScheduler and DDIMScheduler, configured to our schedule, in the loop their docs show,
  driving our network. diffusers is optional (requirements-optional.txt): have_diffusers() says if it is there.

Shapes as in policy.py: N queries, B candidates, H action tokens, A action dim, To obs steps, D width.
"""
import importlib.util

import torch
import torch.nn as nn

import diffusion
import policy


class TFDPeer(nn.Module):
    """DP's TransformerForDiffusion (obs_as_cond, causal_attn, n_cond_layers = 0): the memory is
    [time, obs_0 .. obs_To-1] + a learned position, through a Mish MLP, rebuilt at EVERY denoiser call;
    the decoder is torch's pre-norm nn.TransformerDecoder with additive -inf masks."""

    def __init__(self, cfg: policy.DenoiserConfig):
        super().__init__()
        self.cfg, D, H, To = cfg, cfg.width, cfg.horizon, cfg.n_obs
        self.input_emb, self.pos_emb = nn.Linear(cfg.action_dim, D), nn.Parameter(0.02 * torch.randn(1, H, D))
        self.cond_obs_emb, self.cond_pos_emb = nn.Linear(cfg.obs_dim, D), nn.Parameter(0.02 * torch.randn(1, 1 + To, D))
        self.encoder = nn.Sequential(nn.Linear(D, 4 * D), nn.Mish(), nn.Linear(4 * D, D))
        layer = nn.TransformerDecoderLayer(D, cfg.heads, 4 * D, dropout=cfg.dropout, activation="gelu",
                                           batch_first=True, norm_first=True)
        self.decoder = nn.TransformerDecoder(layer, cfg.layers)
        self.ln_f, self.head = nn.LayerNorm(D), nn.Linear(D, cfg.action_dim)
        additive = lambda allowed: torch.zeros(allowed.shape).masked_fill(~allowed, float("-inf"))
        self.register_buffer("mask", additive(torch.ones(H, H, dtype=torch.bool).tril()), persistent=False)  # (H, H)
        self.register_buffer("memory_mask", additive(policy.obs_memory_mask(To, H)), persistent=False)  # (H, 1+To)

    def forward(self, sample, t, obs):
        """sample (B, H, A) noisy actions, t (B,), obs (B, To, E+P) raw features -> eps (B, H, A)."""
        time_emb = policy.sinusoidal(t, self.cfg.width)[:, None]  # (B, 1, D)
        memory = self.encoder(torch.cat([time_emb, self.cond_obs_emb(obs)], dim=1) + self.cond_pos_emb)  # (B, 1+To, D)
        x = self.input_emb(sample) + self.pos_emb  # (B, H, D)
        x = self.decoder(x, memory, tgt_mask=self.mask, memory_mask=self.memory_mask)
        return self.head(self.ln_f(x))


def peer_sample(peer, sched, obs, n_samples, generator):
    """The peer in our sampling loop: obs (N, To, E+P) -> (N, B, H, A). The obs go in at every denoiser call,
    as TransformerForDiffusion takes them."""
    N, B, H, A = obs.shape[0], n_samples, peer.cfg.horizon, peer.cfg.action_dim
    obs_b = obs.repeat_interleave(B, dim=0)  # (N*B, To, E+P)
    return sched.sample(lambda x, t: peer(x, t, obs_b), (N * B, H, A), generator).reshape(N, B, H, A)


def train_step(forward, opt, batch, generator, sched):
    """One training step of a denoiser `forward(noisy, t, obs)`: the MSE on eps over every token, backward,
    gradient clip, AdamW. The same work for ours and the peer but for the network. batch: obs (B, To, E+P),
    act (B, H, A)."""
    obs, act = batch
    params = [p for group in opt.param_groups for p in group["params"]]
    opt.zero_grad(set_to_none=True)
    eps = torch.randn(act.shape, generator=generator)  # (B, H, A)
    t = torch.randint(0, sched.T, (act.shape[0],), generator=generator)  # (B,)
    loss = ((forward(sched.add_noise(act, eps, t), t, obs) - eps) ** 2).mean()
    loss.backward()
    torch.nn.utils.clip_grad_norm_(params, 1.0)
    opt.step()


# ------------------------------------------------------------------------------ diffusers' schedulers

def have_diffusers() -> bool:
    return importlib.util.find_spec("diffusers") is not None


def diffusers_scheduler(sched: diffusion.DiffusionSchedule):
    """diffusers' scheduler with our betas (cosine, capped at 0.999), clipping to [-1, 1] and epsilon
    prediction, ready for a loop of sched.method's steps (DDIM with sched.eta). -> (scheduler, step kwargs)."""
    from diffusers import DDIMScheduler, DDPMScheduler
    common = dict(num_train_timesteps=sched.T, beta_schedule="squaredcos_cap_v2", clip_sample=True,
                  clip_sample_range=1.0, prediction_type="epsilon")
    if sched.method == "ddpm":
        s = DDPMScheduler(**common, variance_type="fixed_small")
        s.set_timesteps(sched.T)  # [T-1, ..., 0], each step to t - 1
    else:
        s = DDIMScheduler(**common, set_alpha_to_one=True)
        s.set_timesteps(sched.steps)
    # diffusers keeps the schedule in float32; at eta = 1 the first DDIM step's sqrt(1 - abar_prev - sigma^2)
    # cancels there to about 1e-4 of error, so it gets our float64 alpha-bars: the same numbers, unrounded
    s.alphas_cumprod = sched.abar.clone()
    if sched.method == "ddpm":
        return s, {}
    # PITFALL: diffusers' DDIM steps from t to t - T // num_inference_steps, so it cannot take our evenly
    # spaced 99 -> 0 (stride 11 for 10 steps) by itself: hand it our timesteps and the count whose stride is 11
    ours = torch.linspace(sched.T - 1, 0, sched.steps).round().long()
    s.timesteps, s.num_inference_steps = ours, sched.T // int(ours[0] - ours[1])
    return s, {"eta": sched.eta, "use_clipped_model_output": True}


def diffusers_sample(sched: diffusion.DiffusionSchedule, denoise_fn, shape, generator):
    """The loop diffusers' docs show, with the scheduler diffusers_scheduler builds: x_T ~ N(0, I), then
    x = scheduler.step(eps, t, x).prev_sample. Same generator, same order of draws as sched.sample."""
    s, kwargs = diffusers_scheduler(sched)
    x = diffusion.randn(shape, generator)
    for t in s.timesteps:
        eps = denoise_fn(x, torch.full((shape[0],), int(t), dtype=torch.long))
        x = s.step(eps, t, x, generator=generator, **kwargs).prev_sample
    return x
