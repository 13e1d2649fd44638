"""How close each stage runs to the machine, for the bench (python -m repro.bench, section "machine").

For each stage (a cached head training step, an encoder training step, a batched evaluation query, one
robot's query) it measures, in one run and round-robin with the others:
- its FLOPs (torch's FlopCounterMode: the matmuls, convolutions and attention it runs) and its time;
- the machine's rate: a large fp32 torch.mm, the best this CPU does on these threads;
- its kernels alone: every FLOP-carrying op of one call (recorded by a dispatch mode), replayed by
  itself on fresh contiguous inputs of the same shapes. Their time is the ceiling the layers' own shapes
  allow; the rest of the stage's time is everything else it does (elementwise ops, copies, Python).

So a stage's share of the large-mm rate splits into what its small shapes cost and what the code around
them costs. Synthetic inputs of the default sizes: the cost does not depend on the values.
"""
import time
from collections import Counter
from dataclasses import replace

import numpy as np
import torch
from torch.utils._python_dispatch import TorchDispatchMode
from torch.utils.flop_counter import (FlopCounterMode, flop_registry, register_flop_formula, sdpa_backward_flop_count,
                                      sdpa_flop_count)

import data
import diffusion
import encoder
import head
import infer
import policy
import train

A = P = 8          # lh_aloha's action and proprio dims (as the bench's other sections)
MM_SIZE = 2048     # the large matmul: big enough for the BLAS's best rate, small enough to time quickly


def mm_rate(reps: int) -> float:
    """The CPU's sustained fp32 matmul rate in FLOP/s: the median of `reps` (MM_SIZE)^2 x (MM_SIZE)^2 products."""
    a, b = torch.randn(MM_SIZE, MM_SIZE), torch.randn(MM_SIZE, MM_SIZE)
    torch.mm(a, b)
    ts = []
    for _ in range(reps):
        t0 = time.perf_counter()
        torch.mm(a, b)
        ts.append(time.perf_counter() - t0)
    return 2 * MM_SIZE ** 3 / float(np.median(ts))


# ----------------------------------------------------------------------------------------------
# The stages, each one call of a closure

def head_step():
    """One cached To = 16 training step as train.fit runs it: batch, PTP loss, backward, clip, AdamW, EMA."""
    To, hc = 16, head.Config()
    H, E, N = To + data.FUTURE_TOKENS[To], encoder.EncoderModelConfig().emb_dim, 2_000
    g = torch.Generator().manual_seed(0)
    feats, actions = torch.randn(N, E + P, generator=g), torch.rand(N, A, generator=g) * 2 - 1  # (N, E+P), (N, A)
    win = {"obs_idx": torch.randint(0, N, (N, To), generator=g), "act_idx": torch.randint(0, N, (N, H), generator=g),
           "act_pad_before": torch.zeros(N, H, dtype=torch.bool)}
    model = policy.Denoiser(policy.DenoiserConfig(E + P, A, To, H, hc.width, hc.layers, hc.heads, To - 1))
    return fit_step(hc, model, lambda oi: feats[oi], actions, win)


def encoder_step():
    """One stage-1 step as encoder.py runs it: batch 32 of 2 random-cropped 64-px frames through the ResNet,
    the short-context policy's PTP loss, backward, clip, AdamW, EMA."""
    To, ec, mcfg = 2, encoder.Config(), encoder.EncoderModelConfig()
    H, N = To + data.FUTURE_TOKENS[To], 2_000
    g = torch.Generator().manual_seed(0)
    images = torch.randint(0, 256, (N, mcfg.image_size, mcfg.image_size, 3), dtype=torch.uint8, generator=g)
    proprio, actions = torch.randn(N, P, generator=g), torch.rand(N, A, generator=g) * 2 - 1
    win = {"obs_idx": torch.randint(0, N, (N, To), generator=g), "act_idx": torch.randint(0, N, (N, H), generator=g),
           "act_pad_before": torch.zeros(N, H, dtype=torch.bool)}
    model = encoder.ShortContextPolicy(encoder.Encoder(mcfg), policy.Denoiser(
        policy.DenoiserConfig(mcfg.emb_dim + P, A, To, H, past_tokens=To - 1)))

    def obs_fn(oi):  # (B, To) -> (B, To, E+P), as encoder.main's
        emb = model.encoder(images[oi.flatten()], g)
        return torch.cat([emb.view(*oi.shape, -1), proprio[oi]], dim=-1)
    return fit_step(replace(train.Recipe(), batch_size=ec.batch_size, lr=ec.lr), model, obs_fn, actions, win)


def fit_step(recipe, model, obs_fn, actions, win):
    """() -> None: one step of train.fit's loop body (its functions, in its order) on this model."""
    opt, _ = train.make_optimizer(recipe, model)
    ema_params, params = [p.detach().clone() for p in model.parameters()], list(model.parameters())
    rng, gen, sched = np.random.default_rng(0), torch.Generator().manual_seed(0), diffusion.DiffusionSchedule()

    def step():
        opt.zero_grad(set_to_none=True)
        train.forward_backward(recipe, model, sched, policy.ptp_loss, obs_fn, actions, win, rng, gen)
        opt.step()
        train.ema_update(ema_params, params, 0, recipe.ema_power)
    return step


def query(n_envs: int, n_samples: int, method="ddim", steps=diffusion.DDIM_STEPS):
    """One policy query as infer.py times it (sampling + the PTP pick) for n_envs environments."""
    hc, To = head.Config(), head.Config().history
    H, E = To + data.FUTURE_TOKENS[To], encoder.EncoderModelConfig().emb_dim
    torch.manual_seed(0)
    model = policy.Denoiser(policy.DenoiserConfig(E + P, A, To, H, hc.width, hc.layers, hc.heads, To - 1)).eval()
    sched, g = diffusion.DiffusionSchedule(method=method, steps=steps), torch.Generator().manual_seed(0)
    tokens, valid = torch.randn(n_envs, To, E + P, generator=g), torch.ones(n_envs, To - 1, dtype=torch.bool)
    executed = torch.rand(n_envs, To - 1, A, generator=g) * 2 - 1

    @torch.no_grad()
    def run():
        infer.verify_select(policy.sample_actions(model, sched, tokens, n_samples, g, past_valid=valid), executed, valid)
    run.passes = sched.T if method == "ddpm" else steps  # denoiser calls per query
    return run


# ----------------------------------------------------------------------------------------------
# Counting and replaying the FLOP-carrying kernels

# PITFALL: FlopCounterMode knows the CUDA attention kernels only; on the CPU scaled_dot_product_attention runs
# these two, which it would count as zero FLOPs (and KernelRecorder would then skip)
CPU_ATTENTION = torch.ops.aten._scaled_dot_product_flash_attention_for_cpu
if CPU_ATTENTION not in flop_registry:
    register_flop_formula(CPU_ATTENTION)(lambda q, k, v, *args, out_shape=None, **kw: sdpa_flop_count(q, k, v))
    register_flop_formula(torch.ops.aten._scaled_dot_product_flash_attention_for_cpu_backward)(
        lambda grad, q, k, v, *args, out_shape=None, **kw: sdpa_backward_flop_count(grad, q, k, v))

def count_flops(fn) -> int:
    with FlopCounterMode(display=False) as fc:
        fn()
    return int(fc.get_total_flops())


class KernelRecorder(TorchDispatchMode):
    """Records every call of an op that FlopCounterMode counts (mm, addmm, bmm, convolutions, attention, and
    their backward ops): (op, argument spec), where a tensor argument becomes (shape, dtype)."""

    def __init__(self):
        super().__init__()
        self.calls = Counter()

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        kwargs = kwargs or {}
        if func.overloadpacket in flop_registry:
            self.calls[(func, tuple(spec(a) for a in args), tuple((k, spec(v)) for k, v in kwargs.items()))] += 1
        return func(*args, **kwargs)


def spec(a):
    """A hashable stand-in for an op's argument: a tensor -> ("T", shape, dtype), a list -> a tuple."""
    if isinstance(a, torch.Tensor):
        return ("T", tuple(a.shape), a.dtype)
    return tuple(spec(x) for x in a) if isinstance(a, (list, tuple)) else a


def record_kernels(fn) -> Counter:
    rec = KernelRecorder()
    with rec:
        fn()
    return rec.calls


def replay_seconds(calls: Counter, reps: int) -> float:
    """The time of one call's FLOP-carrying kernels, each run alone on fresh contiguous inputs of its shapes
    (median of reps per kernel, times its count)."""
    g = torch.Generator().manual_seed(0)

    def make(a):
        if isinstance(a, tuple) and len(a) == 3 and a[0] == "T":
            _, shape, dtype = a
            return torch.randn(shape, generator=g).to(dtype) if dtype.is_floating_point else torch.ones(shape, dtype=dtype)
        return [make(x) for x in a] if isinstance(a, tuple) else a
    total = 0.0
    with torch.no_grad():
        for (func, args, kwargs), n in calls.items():
            a, kw = [make(x) for x in args], {k: make(v) for k, v in kwargs}
            func(*a, **kw)  # warm-up
            ts = []
            for _ in range(reps):
                t0 = time.perf_counter()
                func(*a, **kw)
                ts.append(time.perf_counter() - t0)
            total += n * float(np.median(ts))
    return total
