"""The diffusion process both training stages and the evaluation share: DDPM training, DDPM/DDIM sampling.

Idea: the denoiser (policy.py) never sees a clean action sequence. It is trained to predict the noise eps
added to one, at a random noise level t of T (add_noise), and sampling runs the process backwards
from pure noise (sample): DDPM's T stochastic steps (SAMPLER, the default, as in the paper's code), or
DDIM's few deterministic ones (DDIM_STEPS: fewer network calls per policy query).
PITFALL: DDIM can mistime a grasp (the gripper closes above the handle), and more DDIM steps do not fix it:
that is why DDPM is the default.

Written by hand from the papers' equations (Ho et al. 2020 "DDPM", Song et al. 2021 "DDIM", Nichol &
Dhariwal 2021 for the cosine schedule) rather than imported, so each step can cite its equation.
Shapes: B batch (or N*B candidates), H action tokens, A action dim; t (B,) long diffusion steps.
"""
import math

import torch

SAMPLER = "ddpm"   # the default sampler (infer.py --method), as in the paper's code: all T stochastic steps
DDIM_STEPS = 10    # DDIM's steps when asked for it (infer.py --method ddim --denoise-steps)


class DiffusionSchedule:
    """DDPM (Ho et al. 2020) with cosine betas (Nichol & Dhariwal 2021), epsilon prediction, clip to [-1, 1].

    Same numbers as diffusers' DDPMScheduler(100, "squaredcos_cap_v2", variance "fixed_small",
    clip_sample=True) and DDIMScheduler(eta=0, set_alpha_to_one=True) stepped with use_clipped_model_output=True;
    only DDIM's step spacing differs."""

    def __init__(self, n_steps=100, method=SAMPLER, steps=DDIM_STEPS, eta=0.0):
        self.T, self.method, self.steps = n_steps, method, steps  # the sampler: ddpm (all T steps) or ddim (steps)
        self.eta = eta  # DDIM's noise: 0 deterministic, 1 the DDPM posterior's variance at DDIM's steps
        abar_fn = lambda u: math.cos((u + 0.008) / 1.008 * math.pi / 2) ** 2  # Nichol & Dhariwal eq. 17
        # on the CPU whatever the model's device: the steps read it with Python ints (a float each), and
        # add_noise moves the rows it needs to the actions' device
        self.betas = torch.tensor([min(1 - abar_fn((i + 1) / n_steps) / abar_fn(i / n_steps), 0.999)  # their eq. 18,
                                   for i in range(n_steps)], dtype=torch.float64, device="cpu")  # capped at 0.999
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
        return mean + var ** 0.5 * randn(x.shape, generator)

    def ddim_step(self, x, eps, t, t_prev, generator=None):
        """DDIM eq. 12: x_prev = sqrt(abar_prev) x0_hat + sqrt(1 - abar_prev - sigma^2) eps_hat + sigma z, where
        eps_hat is the noise that the CLIPPED x0_hat implies (diffusers' use_clipped_model_output=True) and
        sigma = eta * sqrt(beta-tilde) (eq. 16): eta = 0 is deterministic, eta = 1 adds DDPM's posterior noise.
        PITFALL: with the raw eps instead (diffusers' default), every step where the clip bites (the gripper
        dimension sits at +-1) pushes x off the path of its own x0_hat, so more steps do more harm."""
        a, a_prev = float(self.abar[t]), float(self.abar[t_prev]) if t_prev >= 0 else 1.0
        x0 = self.predict_x0(x, eps, t)
        eps = (x - a ** 0.5 * x0) / (1 - a) ** 0.5  # eq. 4 solved for the noise, given the clipped x0
        if self.eta == 0:
            return a_prev ** 0.5 * x0 + (1 - a_prev) ** 0.5 * eps
        sigma = self.eta * ((1 - a_prev) / (1 - a) * (1 - a / a_prev)) ** 0.5
        # a draw at every step, the last (sigma = 0) included, as diffusers draws: the same stream of noise
        return a_prev ** 0.5 * x0 + max(1 - a_prev - sigma ** 2, 0.0) ** 0.5 * eps + sigma * randn(x.shape, generator)

    def sample(self, denoise_fn, shape, generator, noise=None):
        """Reverse process from x_T ~ N(0, I). denoise_fn(x (B,...), t (B,)) -> eps. The generator (or the list
        of generators, see randn) lives on the model's device and draws every random number (the start noise
        unless `noise` is given)."""
        x = noise if noise is not None else randn(shape, generator)
        t_of = lambda t: torch.full((shape[0],), t, dtype=torch.long, device=x.device)  # (B,)
        if self.method == "ddpm":  # all T steps, stochastic
            for t in range(self.T - 1, -1, -1):
                x = self.ddpm_step(x, denoise_fn(x, t_of(t)), t, generator)
            return x
        # DDIM: evenly spaced from T-1 down to 0 ("trailing"-like, so the first step sees the pure noise level
        # training saw at t = T-1; diffusers' default "leading" spacing would start at t = 90 for 10 steps)
        ts = torch.linspace(self.T - 1, 0, self.steps, device="cpu").round().long().tolist()  # [99, 88, ..., 11, 0]
        for t, t_prev in zip(ts, ts[1:] + [-1]):
            x = self.ddim_step(x, denoise_fn(x, t_of(t)), t, t_prev, generator)
        return x


def randn(shape, generator):
    """N(0, I) noise of `shape` from one torch.Generator, or from a list of k generators where generator j
    draws rows j*m .. (j+1)*m-1 (m = shape[0] // k). infer.py gives each episode its own generator, so an
    episode's noise does not depend on which other episodes share the batch (nor on how many there are)."""
    if isinstance(generator, torch.Generator):
        return torch.randn(shape, generator=generator, device=generator.device)
    m = shape[0] // len(generator)
    assert m * len(generator) == shape[0], f"{shape[0]} rows do not split over {len(generator)} generators"
    return torch.cat([torch.randn((m, *shape[1:]), generator=g, device=g.device) for g in generator])
