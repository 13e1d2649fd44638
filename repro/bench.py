"""Benchmark: what each speed-up of the pipeline buys on this CPU, every comparison measured side by side.

Run from the repository root:

    python -m repro.bench            # the full benchmark -> runs/bench.json (a few minutes)
    python -m repro.bench --quick    # fewer repeats: a smoke run, rough numbers (about a minute)
    python -m repro.bench --levers compile,bf16   # + section 6: the training step with each of these levers
    python -m repro.bench --quick --levers loops --rounds 6   # foreach AdamW + EMA vs Python loops
    python -m repro.bench --quick --levers dropout --rounds 6 # what the paper code's dropout 0.3 costs a step
    python -m repro.bench --quick --peer-sizes 64x3           # the peers at the head's size only

Prints ONE table and writes it, with the raw numbers, to --out (atomically). Machines are noisy, so
every number is a median over repeats, the compared variants ALTERNATE within one run (A B B A ...,
never all of A then all of B), and each comparison is quoted as a ratio measured in that same run.
The table's last column says whether a target is met (PASS / MISS), whatever the answer.

1. Caching. Head-training throughput (samples/s, the default head and batch) on cached embeddings vs
   the frozen encoder in the loop on raw frames, at history To = 2, 4, 8, 16. Each variant runs
   head.main itself (exactly `python head.py --history To [--no-cache] --steps K`) in a FRESH process
   on synthetic demos, so the process's peak RSS above its warmed-up baseline is the variant's own
   memory. Targets: cached >= 20x uncached at To = 16; the cached run's own peak memory nearly flat
   in To (To 16 <= 1.5x To 2) while the uncached one grows.
2. Verification overhead. One policy query as infer.py times it (policy.sample_actions + verify_select),
   B = 1, 5, 10 candidates, DDIM 10 steps and DDPM 100 steps, for ONE environment and (DDIM) for
   infer.py's batch of 50, with a randomly initialised head of the default size: latency does not
   depend on the weights. Targets, one environment: B = 5 <= 1.5x B = 1; B = 5 median <= 25 ms.
3. Rolling encoder buffer. The encoder's cost per control step with infer.py's history buffer (encode
   the newest frame only) vs re-encoding all To = 16 frames of the window, for 1 and 50 environments.
4. Environment. Control steps/s of each task (physics + one 64-px render per step) driven by its
   scripted expert; resets and planning are not timed. Target >= 500 steps/s.
5. Stages. The wall time of each pipeline stage, read from the artefacts' own records in --runs/--task
   (encoder.pt and head_*.pt store train_seconds); what is not stored is marked "not recorded".
6. Levers (only with --levers compile,bf16,loops,dropout): train.fit's cached To = 16 step as it is vs
   with torch.compile, under bf16 autocast, with AdamW + EMA as Python loops over the weight tensors, or
   with dropout 0.3 in the decoder (the paper's code),
   alternating round by round in this process; each variant's first call (compilation) is timed apart.

7. Peers (repro/peers.py). What a user would pick instead, at each --peer-sizes: our Denoiser against a
   Diffusion Policy TransformerForDiffusion-style network built from torch's nn.TransformerDecoder (same
   width, layers, heads, tokens and masks), for a training step at the head's batch and one robot's B = 5
   query (DDIM-10, DDPM-100); our sampling loop against diffusers' DDPMScheduler / DDIMScheduler loops
   driving our network, with how far their outputs differ. Ratios ours / peer, target <= 1.0. Without
   diffusers installed its rows say they were skipped.
8. Machine (repro/roofline.py). Each stage's FLOPs over its time, as a share of the CPU's large fp32
   torch.mm rate measured in the same run; beside it the same stage's FLOP-carrying kernels replayed
   alone at their own shapes (the ceiling those shapes allow), and for a query the time of a denoiser
   pass against its FLOPs' time. Targets: head step and evaluation query >= 40%, one robot's query >= 20%.

Only the stages section reads runs/ (read-only); everything else is synthetic, so the benchmark runs
on a clean clone. --threads sets torch's threads (0: torch's default, all cores).
"""
from __future__ import annotations

import contextlib
import io
import json
import os
import subprocess
import sys
import tempfile
import time
from dataclasses import asdict, dataclass, field, fields, replace

import numpy as np
import torch

import cache
import cli
import data
import diffusion
import encoder
import envs
import head
import infer
import policy
import train
from repro import peers, roofline
from repro.records import cpu_model
from repro.jobs import SCALE_DROPOUT  # the dropout lever's rate: the paper code's, as the scale experiment trains

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))  # the repository: its modules import from there
HISTORIES = (2, 4, 8, 16)         # the paper's context lengths
CANDIDATES = (1, 5, 10)           # B: verification samples per query
A = P = 8                         # lh_aloha: [x, y, z, grip] per arm, two arms (actions and proprio)
EPISODE_LEN = 70                  # synthetic demos: about lh_aloha's mean episode length (7,090 frames / 100)
SYN_TASK = "synthetic"            # the task name of the synthetic runs folder
PEER_B = 5                        # peers: candidates per query (infer.py --samples 5)
LEVERS = ("compile", "bf16", "loops", "dropout")  # --levers: torch.compile (inductor), bf16 autocast, AdamW +
                                      # EMA as Python loops over the weight tensors (train.fit's foreach=False),
                                      # and the paper code's dropout 0.3 (a cost, not a speed-up)


@dataclass
class Config:
    """Benchmark the pipeline's speed-ups side by side; print one table, write it as JSON."""
    out: str = field(default="runs/bench.json", metadata={"help": "where to write the JSON report"})
    runs: str = field(default="runs", metadata={"help": "artefacts to read the stage times from (read only)"})
    task: str = field(default="lh_aloha", metadata={"help": "task whose pipeline stage times are reported"})
    quick: bool = field(default=False, metadata={"help": "fewer repeats (< 1 min): every knob still at its "
                                                         "default takes its QUICK value"})
    threads: int = field(default=0, metadata={"help": "torch threads (0: torch's default)"})
    histories: str = field(default=",".join(map(str, HISTORIES)), metadata={"help": "caching: comma-separated To values"})
    rounds: int = field(default=4, metadata={"help": "caching: interleaved rounds, each variant once per round"})
    cached_steps: int = field(default=40, metadata={"help": "caching: training steps of a cached variant"})
    uncached_steps: int = field(default=10, metadata={"help": "caching: training steps of an uncached variant"})
    frames: int = field(default=7000, metadata={"help": "caching: synthetic demo frames (lh_aloha has 7,090)"})
    queries: int = field(default=100, metadata={"help": "verification: DDIM queries timed per B (DDPM: 1/6)"})
    eval_envs: int = field(default=50, metadata={"help": "verification: environments sharing a query in an "
                                                         "evaluation (infer.py steps its --episodes 50 together)"})
    encoder_reps: int = field(default=30, metadata={"help": "rolling buffer: timed steps per variant (50 envs: 1/5)"})
    env_rounds: int = field(default=5, metadata={"help": "environment: interleaved rounds over the tasks"})
    env_steps: int = field(default=100, metadata={"help": "environment: control steps per task and round"})
    peer_sizes: str = field(default="64x3,128x4", metadata={"help": "peers: widthxlayers, comma-separated (default: "
                                                                     "the head's size, and a larger one)"})
    peer_reps: int = field(default=12, metadata={"help": "peers: interleaved rounds (the DDPM-100 rows: every 3rd)"})
    machine_reps: int = field(default=8, metadata={"help": "machine: interleaved rounds of the stages and the large mm"})
    levers: str = field(default="", metadata={"help": "also time the cached training step with these levers, "
                                                      f"comma-separated: {', '.join(LEVERS)} (default none)"})
    lever_steps: int = field(default=12, metadata={"help": "levers: training steps per variant and round"})


QUICK = dict(rounds=1, cached_steps=8, uncached_steps=3, frames=1400, queries=12, encoder_reps=5,
             env_rounds=2, env_steps=40, lever_steps=4, peer_reps=3, machine_reps=3)


def resolve(cfg: Config, given=()) -> Config:
    """--quick: the knobs not set on the command line (given: their field names) and still at their defaults
    take QUICK's values. An explicit flag wins, even one that repeats the default (--quick --lever-steps 12)."""
    if not cfg.quick:
        return cfg
    defaults = {f.name: f.default for f in fields(Config)}
    return replace(cfg, **{k: v for k, v in QUICK.items() if getattr(cfg, k) == defaults[k] and k not in given})


def flags_given(argv) -> set:
    """The Config fields named on a command line: ['--lever-steps', '12', '--quick'] -> {'lever_steps', 'quick'}."""
    return {a[2:].split("=")[0].replace("-", "_") for a in argv if a.startswith("--")}


def command_line(cfg: Config, given=()) -> str:
    """The command this run answers to: python -m repro.bench and the flags given, with their values."""
    flag = lambda f: f"--{f.name.replace('_', '-')}" + ("" if f.type in (bool, "bool") else f" {getattr(cfg, f.name)}")
    return " ".join(["python -m repro.bench"] + [flag(f) for f in fields(Config) if f.name in given
                                                 and (getattr(cfg, f.name) or f.type not in (bool, "bool"))])


def check_config(cfg: Config) -> tuple:
    try:
        hs = tuple(int(h) for h in cfg.histories.split(","))
    except ValueError:
        raise cli.UserError(f"--histories must be comma-separated integers, got {cfg.histories!r}")
    for h in hs:
        if h not in data.FUTURE_TOKENS:
            raise cli.UserError(f"--histories: {h} is not in the paper's table {sorted(data.FUTURE_TOKENS)}")
    for flag in ("rounds", "queries", "encoder_reps", "env_rounds", "env_steps", "peer_reps", "machine_reps"):
        cli.check_range("--" + flag.replace("_", "-"), getattr(cfg, flag), 1)
    cli.check_range("--eval-envs", cfg.eval_envs, 2, 1000)
    cli.check_range("--cached-steps", cfg.cached_steps, 2)  # a step time needs two log lines
    cli.check_range("--uncached-steps", cfg.uncached_steps, 2)
    cli.check_range("--frames", cfg.frames, 2 * EPISODE_LEN, 1_000_000)
    cli.check_range("--threads", cfg.threads, 0)
    cli.check_range("--lever-steps", cfg.lever_steps, 3)  # a step time needs two log lines after the warm-up one
    for lever in parse_levers(cfg):
        if lever not in LEVERS:
            raise cli.UserError(f"--levers: unknown {lever!r}; choose from {', '.join(LEVERS)}")
    parse_peer_sizes(cfg)
    return hs


def parse_peer_sizes(cfg: Config) -> list:
    """--peer-sizes "64x3,128x4" -> [(64, 3), (128, 4)]; a width must split into the head's attention heads."""
    try:
        sizes = [tuple(int(n) for n in s.split("x")) for s in cfg.peer_sizes.split(",")]
    except ValueError:
        sizes = [()]
    heads = head.Config().heads
    if not all(len(s) == 2 and s[0] > 0 and s[0] % heads == 0 and s[1] > 0 for s in sizes):
        raise cli.UserError(f"--peer-sizes must be WIDTHxLAYERS pairs, comma-separated, each width a multiple of "
                            f"{heads} (the heads), e.g. 64x3,128x4; got {cfg.peer_sizes!r}")
    return sizes


def parse_levers(cfg: Config) -> list:
    return [v for v in cfg.levers.split(",") if v]


# ----------------------------------------------------------------------------------------------
# Measuring helpers

def stats_ms(seconds) -> dict:
    s = 1000 * np.asarray(seconds)
    return {"median_ms": float(np.median(s)), "p95_ms": float(np.percentile(s, 95)), "n": int(len(s))}


def timed(fn) -> float:
    t0 = time.perf_counter()
    fn()
    return time.perf_counter() - t0


def rotated(items, r):
    """The round-r order of the compared variants: each one goes first in turn (drift hits all alike)."""
    r %= len(items)
    return list(items[r:]) + list(items[:r])


def _proc_status_kb(key):
    with open("/proc/self/status") as fh:
        for line in fh:
            if line.startswith(key + ":"):
                return int(line.split()[1])
    raise KeyError(key)


def reset_peak_rss() -> float:
    """Start measuring this process's peak RSS from now; returns the RSS now in MB.

    PITFALL: getrusage's ru_maxrss survives exec on Linux (a child started by a big parent inherits the
    parent's peak), so the per-process high-water mark VmHWM is read instead, reset via clear_refs."""
    try:
        with open("/proc/self/clear_refs", "w") as fh:
            fh.write("5")  # resets VmHWM to the current RSS
        return _proc_status_kb("VmRSS") / 1024
    except OSError:  # not Linux: ru_maxrss (bytes on macOS), not resettable
        import resource
        return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / (1024 if sys.platform != "darwin" else 2 ** 20)


def peak_rss() -> float:
    try:
        return _proc_status_kb("VmHWM") / 1024
    except OSError:
        import resource
        return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / (1024 if sys.platform != "darwin" else 2 ** 20)


# ----------------------------------------------------------------------------------------------
# 1. caching: head.main on synthetic demos, one fresh process per variant

def make_synthetic_runs(folder: str, frames: int, seed: int = 0) -> str:
    """A runs folder head.py accepts: demos.npz (random 64-px frames), a random default-size encoder.pt
    and the cache.npz that cache.py builds from them. Throughput does not depend on pixel values."""
    rng = np.random.default_rng(seed)
    n_ep = frames // EPISODE_LEN
    N, S = n_ep * EPISODE_LEN, encoder.EncoderModelConfig().image_size
    d = data.task_dir(folder, SYN_TASK)
    cli.atomic_savez(data.demos_path(folder, SYN_TASK),
                     image=rng.integers(0, 256, (N, S, S, 3), dtype=np.uint8),    # (N, S, S, 3)
                     proprio=rng.uniform(-0.3, 0.3, (N, P)).astype(np.float32),   # (N, P)
                     action=rng.uniform(-0.3, 0.3, (N, A)).astype(np.float32),    # (N, A)
                     episode_ends=np.arange(1, n_ep + 1) * EPISODE_LEN, seeds=np.arange(n_ep),
                     task=np.array(SYN_TASK), settings=np.array("{}"))
    torch.manual_seed(seed)
    mcfg = encoder.EncoderModelConfig()  # the default encoder: 64 px, crop 60, channels 16/32/32, E = 64
    enc = encoder.Encoder(mcfg)
    cli.atomic_save({"config": {"task": SYN_TASK}, "model_config": {**asdict(mcfg), "channels": list(mcfg.channels)},
                     "encoder": enc.state_dict(), "demos_hash": cli.file_hash(data.demos_path(folder, SYN_TASK))},
                     os.path.join(d, "encoder.pt"))
    cache.build_cache(folder, SYN_TASK)
    return folder


def warm_up_runtime():
    """One tiny training (2 steps) and one encoder pass, thrown away. PITFALL: torch's one-time costs (the
    optimiser's lazy imports, kernel caches, thread pools: ~100 MB here) would otherwise count as the variant's
    memory, the same for every variant, hiding how the variant's own memory grows with To."""
    tiny = policy.Denoiser(policy.DenoiserConfig(4, 2, 2, 4, 8, 1, 2, 1))
    win = {k: torch.from_numpy(v) for k, v in data.window_indices([8], 2, 1, 2).items()}
    feats, act = torch.zeros(8, 4), torch.zeros(8, 2)  # (N, E+P), (N, A)
    with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):
        train.fit(head.Config(steps=2, batch_size=4, log_every=1), tiny, diffusion.DiffusionSchedule(), policy.ptp_loss,
                  lambda oi: feats[oi], act, win)
    with torch.no_grad():
        encoder.Encoder(encoder.EncoderModelConfig()).eval()(torch.zeros(2, 64, 64, 3, dtype=torch.uint8))


def caching_child(runs: str, history: str, mode: str, steps: str, threads: str):
    """Run in a fresh process by caching(): one head.main training, then one JSON line on stdout."""
    if int(threads) > 0:
        torch.set_num_threads(int(threads))
    name = f"bench_{mode}"
    cfg = head.Config(task=SYN_TASK, runs=runs, history=int(history), steps=int(steps), log_every=1,
                      no_cache=mode == "uncached", name=name, save_every=0)
    warm_up_runtime()
    base = reset_peak_rss()  # after the imports and torch's one-time costs: what the run itself adds
    head.main(cfg)
    peak = peak_rss()
    ckpt = torch.load(os.path.join(runs, SYN_TASK, f"head_{name}.pt"), weights_only=True)
    step_s = np.diff([0.0] + [sec for _, _, sec in ckpt["curve"]])  # (steps,) one log line per step
    warm = min(2, len(step_s) // 3)  # the first steps pay for allocation and lazy init
    print("BENCH_CHILD " + json.dumps({"step_s": step_s[warm:].tolist(), "base_mb": base, "peak_mb": peak,
                                       "batch": cfg.batch_size, "threads": torch.get_num_threads()}))


def run_caching_child(runs, history, mode, steps, threads) -> dict:
    r = subprocess.run([sys.executable, "-c", "import sys; from repro import bench; bench.caching_child(*sys.argv[1:])",
                        runs, str(history), mode, str(steps), str(threads)],
                       capture_output=True, text=True, cwd=ROOT)
    lines = [ln for ln in r.stdout.splitlines() if ln.startswith("BENCH_CHILD ")]
    if r.returncode != 0 or not lines:
        raise RuntimeError(f"caching child (To={history}, {mode}) failed:\n{r.stderr[-2000:]}")
    return json.loads(lines[-1][len("BENCH_CHILD "):])


def caching(cfg: Config, hs: tuple) -> dict:
    out = {h: {"cached": [], "uncached": []} for h in hs}
    with tempfile.TemporaryDirectory(prefix="bench_runs_") as tmp:
        with contextlib.redirect_stdout(io.StringIO()):  # cache.py's one-line report
            make_synthetic_runs(tmp, cfg.frames)
        for r in range(cfg.rounds):
            for i, h in enumerate(hs):  # A B, then B A at the next history / round
                for mode in rotated(("cached", "uncached"), r + i):
                    steps = cfg.cached_steps if mode == "cached" else cfg.uncached_steps
                    out[h][mode].append(run_caching_child(tmp, h, mode, steps, cfg.threads))
    res = {}
    for h in hs:
        row = {}
        for mode, children in out[h].items():
            sps = [c["batch"] / np.median(c["step_s"]) for c in children]  # one throughput per round
            row[mode] = {"samples_per_s": float(np.median(sps)), "samples_per_s_rounds": sps,
                         "step_ms": float(1000 * np.median([np.median(c["step_s"]) for c in children])),
                         "peak_rss_delta_mb": float(np.median([c["peak_mb"] - c["base_mb"] for c in children])),
                         "peak_rss_mb": float(np.median([c["peak_mb"] for c in children]))}
        paired = [c / u for c, u in zip(row["cached"]["samples_per_s_rounds"], row["uncached"]["samples_per_s_rounds"])]
        row["speedup"] = float(np.median(paired))  # median of the per-round ratios (same round, same load)
        res[h] = row
    first = out[hs[0]]["cached"][0]
    return {"batch": first["batch"], "frames": (cfg.frames // EPISODE_LEN) * EPISODE_LEN, "rounds": cfg.rounds,
            "threads": first["threads"], "by_history": {str(h): v for h, v in res.items()}}


# ----------------------------------------------------------------------------------------------
# 2. verification overhead: one policy query, for one environment and for infer.py's batch of --eval-envs


def default_head():
    """A head of the default size, randomly initialised -> (model in eval mode, schedule, To, H)."""
    hc, To = head.Config(), head.Config().history
    H = To + data.FUTURE_TOKENS[To]
    E = encoder.EncoderModelConfig().emb_dim
    torch.manual_seed(0)
    model = policy.Denoiser(policy.DenoiserConfig(E + P, A, To, H, hc.width, hc.layers, hc.heads, To - 1))
    return model.eval(), diffusion.DiffusionSchedule(), To, H


@torch.no_grad()
def verification(cfg: Config) -> dict:
    """B / B=1 of a query depends on how many environments share it. One environment (a deployed robot): a
    B = 1 call is mostly fixed overhead, which B = 10 shares. infer.py's 50 (an evaluation): the B = 1 call
    already denoises 50 sequences, so the batch is compute-bound and B multiplies its cost nearly B-fold."""
    model, sched, To, H = default_head()
    g = torch.Generator().manual_seed(0)
    inputs = {}
    for n in (1, cfg.eval_envs):
        inputs[n] = (torch.randn(n, To, model.cfg.obs_dim, generator=g),      # (n, To, E+P)
                     torch.ones(n, To - 1, dtype=torch.bool),                 # (n, To-1): mid-episode, all past valid
                     torch.rand(n, To - 1, A, generator=g) * 2 - 1)           # (n, To-1, A): executed actions

    def query(method, steps, B, n):  # the block infer.py times as "policy query"
        tokens, valid, executed = inputs[n]
        cand = policy.sample_actions(model, diffusion.DiffusionSchedule(method=method, steps=steps), tokens, B, g,
                                     past_valid=valid)  # (n, B, H, A)
        infer.verify_select(cand, executed, valid)  # (n,)

    # DDIM-10 at both sizes, DDPM-100 for one environment only (at 50 a B = 10 query takes seconds)
    kinds = (("ddim", 10, 1), ("ddpm", sched.T, 1), ("ddim", 10, cfg.eval_envs))
    variants = [(m, steps, B, n) for m, steps, n in kinds for B in CANDIDATES]
    n_costly = max(2, cfg.queries // 6)          # the costly kinds (DDPM, 50 envs) get a sixth of the timings
    every = max(1, cfg.queries // n_costly)      # ... spread evenly over the rounds
    times = {v: [] for v in variants}
    for v in variants:  # warm-up
        query(*v)
    for r in range(cfg.queries):
        todo = [v for v in variants if (v[0], v[3]) == ("ddim", 1) or r % every == 0]
        for v in rotated(todo, r):
            times[v].append(timed(lambda: query(*v)))
    res = {}
    for method, steps, n in kinds:
        row = {f"B{B}": stats_ms(times[(method, steps, B, n)]) for B in CANDIDATES}
        for B in CANDIDATES[1:]:
            row[f"B{B}_over_B1"] = row[f"B{B}"]["median_ms"] / row["B1"]["median_ms"]
        res[f"{method}{steps}" + (f"_{n}envs" if n > 1 else "")] = row
    return {"head": {"width": model.cfg.width, "layers": model.cfg.layers, "To": To, "H": H,
                     "params": sum(p.numel() for p in model.parameters())},
            "threads": torch.get_num_threads(), **res}  # a key ending _<n>envs: n environments, else one


# ----------------------------------------------------------------------------------------------
# 3. rolling encoder buffer

@torch.no_grad()
def rolling_buffer(cfg: Config) -> dict:
    To = head.Config().history
    torch.manual_seed(0)
    enc = encoder.Encoder(encoder.EncoderModelConfig()).eval()  # the default size; cost does not depend on weights
    S, E = enc.cfg.image_size, enc.cfg.emb_dim
    rng = np.random.default_rng(0)
    res = {}
    for n, reps in ((1, cfg.encoder_reps), (50, max(2, cfg.encoder_reps // 5))):
        frames = torch.from_numpy(rng.integers(0, 256, (n, To, S, S, 3), dtype=np.uint8))  # (n, To, S, S, 3)
        variants = {"rolling": lambda: enc(frames[:, -1]),                             # (n, E): infer.py's buffer
                    "reencode": lambda: enc(frames.flatten(0, 1)).view(n, To, E)}      # (n, To, E)
        times = {k: [] for k in variants}
        for k in variants:
            variants[k]()  # warm-up
        for r in range(reps):
            for k in rotated(list(variants), r):
                times[k].append(timed(variants[k]))
        row = {k: stats_ms(v) for k, v in times.items()}
        row["speedup"] = row["reencode"]["median_ms"] / row["rolling"]["median_ms"]
        res[str(n)] = row
    return {"To": To, "frames_per_step": {"rolling": 1, "reencode": To}, "by_envs": res,
            "threads": torch.get_num_threads()}


# ----------------------------------------------------------------------------------------------
# 4. environment speed

def environment(cfg: Config) -> dict:
    pool = {t: envs.make(t, image_size=64) for t in envs.TASKS}  # 64 px: the policy's frames
    state = {}

    def fresh(task, seed):  # reset and plan (not timed)
        env = pool[task]
        env.reset(seed=seed)
        state[task] = {"plan": env.expert(np.random.default_rng([seed, 1])), "i": 0, "seed": seed}

    for t in pool:
        fresh(t, 0)
    times = {t: [] for t in pool}
    for r in range(cfg.env_rounds):
        for task in rotated(list(pool), r):
            env, spent = pool[task], 0.0
            for _ in range(cfg.env_steps):
                s = state[task]
                if s["i"] >= min(len(s["plan"]), env.max_steps):
                    fresh(task, s["seed"] + 1)
                    s = state[task]
                t0 = time.perf_counter()
                _, _, terminated, truncated, _ = env.step(s["plan"][s["i"]])  # physics + 64-px render
                spent += time.perf_counter() - t0
                s["i"] += 1
                if terminated or truncated:
                    s["i"] = len(s["plan"])
            times[task].append(cfg.env_steps / spent)
    for env in pool.values():
        env.close()
    return {task: {"steps_per_s": float(np.median(v)), "rounds": [float(x) for x in v], "image_size": 64}
            for task, v in times.items()}


# ----------------------------------------------------------------------------------------------
# 5. stage times from the artefacts' own records

IGNORED = {"runs", "device", "resume", "save_every", "task", "name", "log_every", "future", "past_tokens", "gifs",
           "gif_size", "head", "history"}  # settings that do not change a stage's work (or are implied by the file's name)


def non_default(saved: dict, default) -> list:
    ref = asdict(default)
    return [f"{k}={saved[k]}" for k in sorted(saved) if k in ref and k not in IGNORED and saved[k] != ref[k]]


def stages(cfg: Config) -> dict:
    d = data.task_dir(cfg.runs, cfg.task)
    rows = {}

    def from_ckpt(stage, fname, default, what):
        path = os.path.join(d, fname)
        if not os.path.exists(path):
            rows[stage] = {"seconds": None, "note": f"not recorded ({path} absent)"}
            return
        try:
            ckpt = torch.load(path, map_location="cpu", weights_only=True)
            sec, conf = ckpt.get("train_seconds"), ckpt.get("config", {})
        except Exception as e:
            rows[stage] = {"seconds": None, "note": f"not recorded ({path} unreadable: {type(e).__name__})"}
            return
        odd = non_default(conf, default)
        rows[stage] = {"seconds": None if sec is None else float(sec), "steps": conf.get("steps"), "file": path,
                       "note": f"{conf.get('steps')} {what}; " + ("default settings" if not odd else
                                                                   "NON-default: " + ", ".join(odd))}

    rows["demos"] = {"seconds": None, "note": "not recorded (demos.npz stores no time; data.py prints it)"}
    from_ckpt("encoder", "encoder.pt", encoder.Config(), "steps")
    rows["cache"] = {"seconds": None, "note": "not recorded (cache.npz stores no time; cache.py prints it)"}
    from_ckpt("head", "head_h16_ptp_s0.pt", head.Config(), "steps")
    ev = os.path.join(d, "eval_h16_ptp_s0_5.json")
    if os.path.exists(ev):
        try:
            with open(ev) as fh:
                summary = json.load(fh)
            odd = non_default(summary["config"], infer.Config())
            rows["eval"] = {"seconds": None, "query_ms_batched": summary.get("query_ms_batched"),
                            "note": f"not recorded (only the policy query: {summary.get('query_ms_batched', 0):.0f}"
                                    f" ms per batched call of {summary['config']['episodes']} episodes); "
                                    + ("default settings" if not odd else "NON-default: " + ", ".join(odd))}
        except (ValueError, KeyError, OSError) as e:
            rows["eval"] = {"seconds": None, "note": f"not recorded ({ev} unreadable: {type(e).__name__})"}
    else:
        rows["eval"] = {"seconds": None, "note": f"not recorded ({ev} absent)"}
    return {"runs": d, **rows}


# ----------------------------------------------------------------------------------------------
# 6. levers (--levers): the cached training step with one more speed-up switched on

def levers(cfg: Config) -> dict:
    """train.fit's cached To = 16 step (default head and batch, synthetic cache) as it is vs with each lever,
    the variants alternating round by round in this one process. Each variant has its own model, so a
    compiled one stays compiled; its first call (the compilation) is timed apart and never counted."""
    To, hc = HISTORIES[-1], head.Config()
    H, E, N = To + data.FUTURE_TOKENS[To], encoder.EncoderModelConfig().emb_dim, 2_000
    g = torch.Generator().manual_seed(0)
    feats, actions = torch.randn(N, E + P, generator=g), torch.rand(N, A, generator=g) * 2 - 1  # (N, E+P), (N, A)
    win = {"obs_idx": torch.randint(0, N, (N, To), generator=g), "act_idx": torch.randint(0, N, (N, H), generator=g),
           "act_pad_before": torch.zeros(N, H, dtype=torch.bool)}
    sched, fit_cfg = diffusion.DiffusionSchedule(), replace(hc, steps=cfg.lever_steps, log_every=1, save_every=0)

    def variant(lever):  # -> () -> per-step seconds of one fit call, the first step (lazy init) dropped
        torch.manual_seed(0)
        model = policy.Denoiser(policy.DenoiserConfig(E + P, A, To, H, hc.width, hc.layers, hc.heads, To - 1,
                                                      dropout=SCALE_DROPOUT if lever == "dropout" else 0.0))
        net = torch.compile(model) if lever == "compile" else model  # shares model's parameters

        def loss_fn(_, *args):
            with torch.autocast("cpu", dtype=torch.bfloat16, enabled=lever == "bf16"):
                return policy.ptp_loss(net, *args)

        def run():
            with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):  # tqdm
                _, curve, _ = train.fit(fit_cfg, model, sched, loss_fn, lambda oi: feats[oi], actions, win,
                                        foreach=lever != "loops")
            return np.diff([sec for _, _, sec in curve])
        return run

    names = ["as it is"] + parse_levers(cfg)
    runs, first_s, steps = {n: variant(n) for n in names}, {}, {n: [] for n in names}
    for n in names:  # warm-up call: compiles, allocates
        first_s[n] = timed(runs[n])
    for r in range(cfg.rounds):
        for n in rotated(names, r):
            steps[n].append(float(np.median(runs[n]())))
    base = np.median(steps["as it is"])
    return {"batch": hc.batch_size, "To": To, "by_lever": {
        n: {"step_ms": float(1000 * np.median(steps[n])), "speedup": float(base / np.median(steps[n])),
            "first_call_s": first_s[n]} for n in names}}


# ----------------------------------------------------------------------------------------------
# 7. peers: what a user would pick instead, side by side

def peer_size(cfg: Config, width: int, layers: int) -> dict:
    """At one size: our Denoiser against TFDPeer (a training step at the head's batch; one robot's B = 5 query,
    DDIM-10 and DDPM-100), and our sampling loop against diffusers' driving our network (the same query)."""
    hc, To = head.Config(), head.Config().history
    H, E = To + data.FUTURE_TOKENS[To], encoder.EncoderModelConfig().emb_dim
    mcfg = policy.DenoiserConfig(E + P, A, To, H, width, layers, hc.heads, To - 1)
    torch.manual_seed(0)
    nets = {"ours": policy.Denoiser(mcfg), "peer": peers.TFDPeer(mcfg)}
    g = torch.Generator().manual_seed(0)
    batch = (torch.randn(hc.batch_size, To, E + P, generator=g), torch.rand(hc.batch_size, H, A, generator=g) * 2 - 1)
    obs = torch.randn(1, To, E + P, generator=g)  # (1, To, E+P): one robot's query
    opts = {k: torch.optim.AdamW(m.parameters(), lr=1e-4, betas=(0.9, 0.95)) for k, m in nets.items()}
    forward = {"ours": lambda x, t, o: nets["ours"](x, t, nets["ours"].encode_obs(o)), "peer": nets["peer"]}
    samplers = {"ddim10": diffusion.DiffusionSchedule(method="ddim", steps=10), "ddpm100": diffusion.DiffusionSchedule()}
    memory = nets["ours"].encode_obs(obs).detach().repeat_interleave(PEER_B, dim=0)  # (B, To, D)
    denoise = lambda x, t: nets["ours"](x, t, memory)

    def train(k):
        nets[k].train()
        peers.train_step(forward[k], opts[k], batch, g, samplers["ddpm100"])

    @torch.no_grad()
    def query(k, s):
        nets[k].eval()
        (policy.sample_actions if k == "ours" else peers.peer_sample)(nets[k], samplers[s], obs, PEER_B, g)

    @torch.no_grad()
    def loop(k, s, gen=g):  # our network in our loop or in diffusers'
        nets["ours"].eval()
        run = samplers[s].sample if k == "ours" else lambda *a: peers.diffusers_sample(samplers[s], *a)
        return run(denoise, (PEER_B, H, A), gen)

    variants = {("train", k): lambda k=k: train(k) for k in nets}
    variants.update({(f"{s} query", k): lambda k=k, s=s: query(k, s) for s in samplers for k in nets})
    agree = {}
    if peers.have_diffusers():
        variants.update({(f"{s} loop", k): lambda k=k, s=s: loop(k, s) for s in samplers for k in ("ours", "diffusers")})
        agree = {s: float((loop("ours", s, torch.Generator().manual_seed(1)) -
                           loop("diffusers", s, torch.Generator().manual_seed(1))).abs().max()) for s in samplers}
    times = {v: [] for v in variants}
    for v in variants:  # warm-up
        variants[v]()
    for r in range(cfg.peer_reps):
        todo = [v for v in variants if not v[0].startswith("ddpm100") or r % 3 == 0]  # DDPM-100: 10x a DDIM-10 call
        for v in rotated(todo, r):
            times[v].append(timed(variants[v]))
    res = {f"{what} {k}": stats_ms(ts) for (what, k), ts in times.items()}
    for what in dict.fromkeys(w for w, _ in variants):
        ours_k, peer_k = f"{what} ours", next(f"{what} {k}" for w, k in variants if w == what and k != "ours")
        res[f"{what} ratio"] = res[ours_k]["median_ms"] / res[peer_k]["median_ms"]
    return {"width": width, "layers": layers, "heads": hc.heads, "params": {k: sum(p.numel() for p in m.parameters())
            for k, m in nets.items()}, "agree_max_abs": agree, **res}


def peer_comparison(cfg: Config) -> dict:
    return {"diffusers": peers.have_diffusers(), "B": PEER_B, "batch": head.Config().batch_size,
            "by_size": {f"{w}x{n}": peer_size(cfg, w, n) for w, n in parse_peer_sizes(cfg)}}


# ----------------------------------------------------------------------------------------------
# 8. machine: each stage's FLOP rate against the CPU's large-matmul rate (repro/roofline.py)

def machine(cfg: Config) -> dict:
    stages = {"head_step": roofline.head_step(), "encoder_step": roofline.encoder_step(),
              "eval_query": roofline.query(cfg.eval_envs, PEER_B), "robot_query": roofline.query(1, PEER_B)}
    flops, kernels = {}, {}
    for k, fn in stages.items():
        fn()  # warm-up (optimiser state, thread pools)
        flops[k], kernels[k] = roofline.count_flops(fn), roofline.record_kernels(fn)
    times, rates = {k: [] for k in stages}, []
    for r in range(cfg.machine_reps):
        rates.append(roofline.mm_rate(3))
        for k in rotated(list(stages), r):
            times[k].append(timed(stages[k]))
    peak, res = float(np.median(rates)), {}
    for k, fn in stages.items():
        sec, alone = float(np.median(times[k])), roofline.replay_seconds(kernels[k], max(3, cfg.machine_reps))
        row = {"seconds": sec, "flop": flops[k], "flop_per_s": flops[k] / sec, "share": flops[k] / sec / peak,
               "kernels_alone_s": alone, "kernels_share": flops[k] / alone / peak}
        if hasattr(fn, "passes"):  # a query: its denoiser passes against their FLOPs' time at the mm rate
            row.update(passes=fn.passes, pass_ms=1000 * sec / fn.passes,
                       overhead=sec / (flops[k] / peak))
        res[k] = row
    return {"cpu": cpu_model(), "mm_size": roofline.MM_SIZE, "mm_flop_per_s": peak, "mm_rounds": rates,
            "threads": torch.get_num_threads(), "eval_envs": cfg.eval_envs, "B": PEER_B, "stages": res}


# ----------------------------------------------------------------------------------------------
# The table

def verdict(ok: bool) -> str:
    return "PASS" if ok else "MISS"


def table_rows(rep: dict, hs: tuple) -> list:
    """(section, measurement, value, comparison / target) rows of the one table."""
    rows = []
    c = rep["caching"]["by_history"]
    for h in hs:
        r = c[str(h)]
        for mode in ("cached", "uncached"):
            m = r[mode]
            rows.append(("caching", f"To={h:<2} {mode} head training", f"{m['samples_per_s']:,.0f} samples/s",
                         f"peak +{m['peak_rss_delta_mb']:.0f} MB (RSS {m['peak_rss_mb']:.0f} MB)"))
        target = f"target >= 20x: {verdict(r['speedup'] >= 20)}" if h == 16 else ""
        rows.append(("caching", f"To={h:<2} cached / uncached", f"{r['speedup']:.1f}x", target))
    if "2" in c and "16" in c:
        for mode in ("cached", "uncached"):
            own = c["16"][mode]["peak_rss_delta_mb"] / max(c["2"][mode]["peak_rss_delta_mb"], 1e-9)
            whole = c["16"][mode]["peak_rss_mb"] / c["2"][mode]["peak_rss_mb"]
            note = f"whole process {whole:.2f}x" + (f"; target <= 1.5x: {verdict(own <= 1.5)}" if mode == "cached" else "")
            rows.append(("caching", f"{mode} own peak memory To=16 / To=2", f"{own:.2f}x", note))
    v = rep["verification"]
    many = next(k for k in v if k.startswith("ddim10_") and k.endswith("envs"))  # ddim10_<--eval-envs>envs
    for key in ("ddim10", "ddpm100", many):
        for B in CANDIDATES:
            s = v[key][f"B{B}"]
            note = ""
            if key == "ddim10" and B == 5:
                note = f"target <= 25 ms: {verdict(s['median_ms'] <= 25)}"
            rows.append(("verify", f"{key} B={B:<2} policy query", f"{s['median_ms']:.1f} ms",
                         f"p95 {s['p95_ms']:.1f} ms" + (f"; {note}" if note else "")))
        for B in CANDIDATES[1:]:
            ratio = v[key][f"B{B}_over_B1"]
            note = f"target <= 1.5x: {verdict(ratio <= 1.5)}" if (key, B) == ("ddim10", 5) else ""
            rows.append(("verify", f"{key} B={B} / B=1", f"{ratio:.2f}x", note))
    rb = rep["rolling_buffer"]
    for n, r in rb["by_envs"].items():
        rows.append(("rolling", f"{n} env(s): buffer, 1 new frame/step", f"{r['rolling']['median_ms']:.2f} ms/step",
                     f"p95 {r['rolling']['p95_ms']:.2f} ms"))
        rows.append(("rolling", f"{n} env(s): re-encode {rb['To']} frames/step", f"{r['reencode']['median_ms']:.2f} ms/step",
                     f"{r['speedup']:.1f}x the buffer (at queries only, chunk 8: {r['reencode']['median_ms'] / 8:.2f} ms/step)"))
    for task, r in rep["environment"].items():
        rows.append(("env", f"{task} step + 64-px render", f"{r['steps_per_s']:,.0f} steps/s",
                     f"target >= 500: {verdict(r['steps_per_s'] >= 500)}"))
    rows += peer_rows(rep["peers"]) + machine_rows(rep["roofline"])
    rows += lever_rows(rep["levers"]) if "levers" in rep else []
    for stage in ("demos", "encoder", "cache", "head", "eval"):
        s = rep["stages"][stage]
        val = "-" if s["seconds"] is None else f"{s['seconds']:.0f} s ({s['seconds'] / 60:.1f} min)"
        rows.append(("stages", stage, val, s["note"]))
    return rows


def peer_rows(res: dict) -> list:
    rows = []
    for size, r in res["by_size"].items():
        at = f"{size} ({r['params']['ours'] / 1e3:.0f}k params)"
        for what, peer in (("train", "TFD peer"), ("ddim10 query", "TFD peer"), ("ddpm100 query", "TFD peer"),
                           ("ddim10 loop", "diffusers"), ("ddpm100 loop", "diffusers")):
            if f"{what} ratio" not in r:
                continue
            other = "peer" if peer == "TFD peer" else "diffusers"
            step = f"batch {res['batch']}" if what == "train" else f"B={res['B']}"
            agree = r["agree_max_abs"].get(what.split()[0])
            rows.append(("peers", f"{at} {what} ({step}), ours / {peer}",
                         f"{r[f'{what} ours']['median_ms']:.1f} / {r[f'{what} {other}']['median_ms']:.1f} ms",
                         f"{r[f'{what} ratio']:.2f}x" + (f"; outputs agree to {agree:.0e}" if agree is not None else "")
                         + f"; target <= 1.0: {verdict(r[f'{what} ratio'] <= 1.0)}"))
    if not res["diffusers"]:
        rows.append(("peers", "diffusers' DDPM / DDIM loops", "-",
                     "skipped: diffusers is not installed (pip install -r requirements-optional.txt)"))
    return rows


MACHINE_STAGES = {  # key -> (label, target share of the large-mm rate or None)
    "head_step": ("head training step (batch 96, To=16)", 0.40),
    "encoder_step": ("encoder training step (batch 32, To=2)", None),
    "eval_query": ("evaluation query ({envs} envs, B={B}, DDIM-10)", 0.40),
    "robot_query": ("one robot's query (B={B}, DDIM-10)", 0.20)}


def machine_rows(res: dict) -> list:
    rows = [("machine", "CPU", res["cpu"], f"{res['threads']} torch thread(s)"),
            ("machine", f"fp32 torch.mm {res['mm_size']}^3", f"{res['mm_flop_per_s'] / 1e9:.0f} GFLOP/s",
             "the machine's rate: every share below is of it")]
    for k, (label, target) in MACHINE_STAGES.items():
        r = res["stages"][k]
        goal = "" if target is None else f"; target >= {target:.0%}: {verdict(r['share'] >= target)}"
        rows.append(("machine", label.format(envs=res["eval_envs"], B=res["B"]), f"{1000 * r['seconds']:.1f} ms",
                     f"{r['flop'] / 1e9:.2f} GFLOP at {r['flop_per_s'] / 1e9:.0f} GFLOP/s = {r['share']:.0%} of mm; "
                     f"its kernels alone {1000 * r['kernels_alone_s']:.1f} ms = {r['kernels_share']:.0%}, the "
                     f"shapes' ceiling{goal}"))
        if "overhead" in r:
            rows.append(("machine", f"  per denoiser pass ({r['passes']} a query)", f"{r['pass_ms']:.2f} ms",
                         f"{r['overhead']:.1f}x its FLOPs' time at the mm rate"))
    return rows


def lever_rows(res: dict) -> list:
    rows = []
    for n, r in res["by_lever"].items():
        note = f"first call {r['first_call_s']:.1f} s" + ("" if n == "as it is" else f"; {r['speedup']:.2f}x as it is")
        rows.append(("levers", f"To={res['To']} cached step, {n}", f"{r['step_ms']:.1f} ms", note))
    return rows


def format_table(rows) -> str:
    head_row = ("section", "measurement", "median", "comparison / target")
    w = [max(len(str(r[i])) for r in [head_row, *rows]) for i in range(3)]
    line = lambda r: f"{r[0]:<{w[0]}}  {r[1]:<{w[1]}}  {r[2]:>{w[2]}}  {r[3]}".rstrip()
    return "\n".join([line(head_row), "-" * (sum(w) + 6 + 20)] + [line(r) for r in rows])


def main(cfg: Config, given=()) -> dict:
    cfg = resolve(cfg, given)
    hs = check_config(cfg)
    cli.check_task(cfg.task)
    out_dir = os.path.dirname(os.path.abspath(cfg.out))
    try:
        cli.check_writable(out_dir)  # now, not after minutes of measuring
    except cli.UserError:
        raise cli.UserError(f"cannot write to {out_dir}; pass a writable --out")
    if cfg.threads > 0:
        torch.set_num_threads(cfg.threads)
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    cores = os.cpu_count() or 1
    print(f"bench: torch {torch.__version__}, {torch.get_num_threads()} thread(s), {cores} core(s), load {load:.2f}"
          f"{'  (machine busy: timings are inflated and noisy)' if load > 0.5 * cores else ''}"
          f"{' | --quick: rough numbers' if cfg.quick else ''}")
    t0, rep = time.time(), {}
    sections = [("caching", lambda: caching(cfg, hs)), ("verification", lambda: verification(cfg)),
                ("rolling_buffer", lambda: rolling_buffer(cfg)), ("environment", lambda: environment(cfg)),
                ("stages", lambda: stages(cfg)), ("peers", lambda: peer_comparison(cfg)),
                ("roofline", lambda: machine(cfg))] + ([("levers", lambda: levers(cfg))] if cfg.levers else [])
    for name, fn in sections:
        t1 = time.time()
        rep[name] = fn()
        print(f"  {name}: {time.time() - t1:.1f} s", flush=True)
    rows = table_rows(rep, hs)
    print(format_table(rows))
    rep = {"config": asdict(cfg), "command": command_line(cfg, given),
           "machine": {"torch": torch.__version__, "threads": torch.get_num_threads(), "cores": cores,
                       "load_at_start": load},
           "seconds": time.time() - t0, "finished": time.strftime("%Y-%m-%d %H:%M"), **rep,
           "table": [list(r) for r in rows]}
    cli.atomic_write_bytes(cfg.out, (json.dumps(rep, indent=1) + "\n").encode())
    print(f"bench done in {rep['seconds']:.0f} s -> {cfg.out}")
    return rep


if __name__ == "__main__":
    sys.argv[0] = "python -m repro.bench"  # argparse names the command in --help as it is typed
    cli.run_main(lambda cfg: main(cfg, flags_given(sys.argv[1:])),
                 cli.parse_config(Config, description=__doc__.split("\n")[0]))
