"""Reproduce the paper's experiments at CPU scale: one command trains what is missing, evaluates, and reports.

Every experiment is a list of jobs, and every job is one command of a stage (encoder.py, cache.py,
head.py, infer.py, predictability.py): the report can show the exact command behind each number, and
you can rerun any of them by hand. A job is skipped when its artefact already exists and is linked to
its inputs by hash (a head trained on the current encoder with the same flags; an evaluation of the
current head file with the same flags), so a killed run resumes where it stopped and a rerun only
rewrites the report. A training job killed mid-run continues from its resumable state (`--resume`).

    experiment      what it trains / evaluates (per task)                           paper
    main            diffusion & regression x {PTP, no-PTP, no-history}, B=1, chunk 8  Table 1
    history         PTP heads at history 2, 4, 8, 16                                  Fig. 6
    diagnostic      h16 heads (PTP, no-PTP) with the history shuffled / truncated     (ours)
    verify          B = 1, 3, 5, 10, PTP pick vs random pick: closed loop (chunk 1,   Fig. 7
                    DDIM-10 for its cost; B = 1, 3, 5 also with DDPM) and an under-trained
                    (1,000-step) head
    predictability  eps_expert / eps_policy, K = 1 and 15, for c = none/half/full     Fig. 2, 5
    caching         success vs training minutes, cached vs uncached (--no-cache)      Fig. 8
    ablations       encoder- vs decoder-PTP (A.1), chunk 1 vs 8 (A.2), past actions   App. A
                    as inputs with and without PTP (A.3)
    budget          the diffusion rows of the main table at lr 1e-3 x 6000 steps (the    (ours)
                    old default) and x 12000 steps, on the two history tasks

    python experiments.py --only main                   # the main table, one training seed, 3 tasks (83-116 min)
    python experiments.py --only main --head-batch 64 --runs runs_b64   # the same at batch 64 (73 min, session 18)
    python experiments.py --only main --task lh_square  # one task
    python experiments.py --only main --seeds 3 --family diffusion   # + seeds 1, 2 of the diffusion rows
    python experiments.py                               # everything (see README for the times)
    python experiments.py --report                      # only rewrite runs/results.md and the figures
    python experiments.py --dry-run                     # list the jobs still to run, run nothing

Writes  runs/results.md, runs/fig_*.png, runs/experiments.json (every job: command, seconds, exit code),
        runs/logs/<job>.log (each job's own output)
Jobs run --jobs at a time, each with cores/jobs threads: two 1-thread jobs side by side were measured at
1.23x the throughput of one 2-thread job on this 2-core machine (8.8 vs 14.3 head steps/s each).
"""
from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import time
from dataclasses import asdict, dataclass, field, fields, replace

import numpy as np
import torch

import cli
import data
import encoder
import head
import infer
import predictability
import report
import train

UNCACHED_STEP_COST = 15  # an h16 --no-cache step against a cached one: 15x in session 17's caching run (6.7-7.0
#                          against 0.4-0.5 steps/s, each beside one other job), 13-18x in bench.py. Without it
#                          start_order ran the 300-step uncached head, the longest job, after the cached ones.
EXPERIMENTS = ("main", "history", "diagnostic", "verify", "predictability", "caching", "ablations", "budget")
TASKS = ("lh_aloha", "lh_square", "square")
SAMPLES = (1, 3, 5, 10)              # verification budgets
UNDER_TRAINED_STEPS = 1000           # the "under-trained checkpoint" of the verification experiment
DEFAULT_SAMPLER = (infer.Config.method, infer.Config.denoise_steps)   # infer.py's: DDPM in all 100 steps
CLOSED_LOOP_SAMPLER = ("ddim", 10)   # verify's closed-loop evals sample with DDIM in 10 steps instead: chunk 1
                                     # queries the policy 8x as often and B = 10 denoises 10 candidates a query;
                                     # session 16, lh_square, B = 1: 58 s with DDIM-10, 432 s with DDPM; B = 10 ~5x
DEFAULT_CLOSED_LOOP_SAMPLES = (1, 3, 5)  # ... and the closed loop with the default sampler up to the paper's B = 5:
                                     # a B = 5 DDPM closed-loop eval took 10-19 min on one thread (sessions 17-18)
VERIFY_SETTINGS = (  # verify's evals, in the report's order: (under-trained head?, chunk, sampler, budgets B)
    (False, 1, CLOSED_LOOP_SAMPLER, SAMPLES), (False, 1, DEFAULT_SAMPLER, DEFAULT_CLOSED_LOOP_SAMPLES),
    (True, 8, DEFAULT_SAMPLER, SAMPLES))
CACHED_STEPS = (1000, 2000, 3000)    # caching curve: shorter cached runs (+ the main 4000-step head) ...
UNCACHED_STEPS = (150, 300)          # ... against uncached runs of comparable wall-clock time
REPORT_SEEDS = 3                     # the main table shows every training seed 0..2 that exists (paper: 3)
ABLATION_RUNS = "ablation_encoder_noptp"  # runs/<this>/<task>/: an encoder trained WITHOUT PTP, and its heads
BUDGETS = ((1e-3, 6000), (1e-3, 12000))  # budget: other (lr, steps) recipes for each diffusion row: head.py's
                                     # default until session 7, and the same lr at twice the steps
BUDGET_TASKS = ("lh_aloha", "lh_square")  # where the 0.90 bar applies


@dataclass
class Config:
    """Train what is missing, evaluate, and write runs/results.md with figures."""
    only: str = field(default="", metadata={"help": f"comma-separated experiments (default all): {', '.join(EXPERIMENTS)}"})
    task: str = field(default="", metadata={"help": f"comma-separated tasks (default all): {', '.join(TASKS)}"})
    seeds: int = field(default=1, metadata={"help": "training seeds of the main table's heads (paper: 3)"})
    family: str = field(default="", metadata={"help": "main table: train only the 'diffusion' or the 'regression' "
                                                      "rows (default both)"})
    episodes: int = field(default=50, metadata={"help": "held-out episodes per evaluation (the same seeds for all)"})
    jobs: int = field(default=2, metadata={"help": "jobs run side by side (each gets cores/jobs threads)"})
    threads: int = field(default=0, metadata={"help": "torch threads per job (0: cores/jobs; 1 beside another run)"})
    runs: str = field(default="runs", metadata={"help": "root folder of all artefacts"})
    head_steps: int = field(default=head.Config.steps, metadata={"help": "optimiser steps of every full-length head (head.py's default)"})
    head_batch: int = field(default=head.Config.batch_size, metadata={"help": "samples per step of every head (head.py's default)"})
    encoder_steps: int = field(default=encoder.Config.steps, metadata={"help": "optimiser steps of every encoder (encoder.py's default)"})
    report: bool = field(default=False, metadata={"help": "only write the report from what exists"})
    dry_run: bool = field(default=False, metadata={"help": "print the jobs still to run, run nothing"})


# ------------------------------------------------------------------------------------------------ JOBS
@dataclass
class Job:
    key: str                 # unique: "lh_aloha head h16_ptp_s0"
    argv: list               # the stage command, e.g. ["head.py", "--task", "lh_aloha", "--history", "16"]
    experiment: str          # the first experiment that asked for it (its time is counted there)
    deps: list = field(default_factory=list)
    check: object = None     # () -> True when the job's artefact exists and matches its inputs
    artefact: str = ""       # the model file a training job writes (its checkpoint records the training time)
    cost: float = 0.0        # rough relative run time of a head (steps x batch x tokens, x UNCACHED_STEP_COST
    #                          without the cache): see start_order

    @property
    def command(self):
        return "python " + " ".join(self.argv)


def _load(path):
    try:
        return torch.load(path, map_location="cpu", weights_only=False)
    except Exception:
        return None


BOOKKEEPING = {"task", "runs", "device", "log_every", "name", "save_every", "resume"}  # change nothing trained


def same_config(got: dict, want) -> bool:
    """A checkpoint's recorded config against the wanted one (a dataclass), on every field that changes what
    is trained: a new default --lr or --batch-size retrains, a new --log-every does not. A field the
    checkpoint lacks (it predates the flag) counts as that flag's default."""
    def same(a, b):  # floats by isclose: an lr from arithmetic (3 * 1e-3) is not == 0.003 from the command line
        return math.isclose(a, b, rel_tol=1e-9) if isinstance(a, float) and isinstance(b, float) else a == b
    return all(same(got.get(f.name, f.default), getattr(want, f.name)) for f in fields(want)
               if f.name not in BOOKKEEPING)


def head_file(runs, task, name):
    return os.path.join(runs, task, f"head_{name}.pt")


def head_args(task, history, steps, seed=0, past_tokens=-1, regression=False, no_cache=False, past_actions=False,
              name="", lr=head.Config.lr, batch=head.Config.batch_size, no_obs_mask=False, zero_unsupervised=False):
    argv = ["head.py", "--task", task, "--history", str(history)]
    argv += ["--past-tokens", str(past_tokens)] if past_tokens >= 0 else []
    argv += ["--regression"] if regression else []
    argv += ["--seed", str(seed)] if seed else []
    argv += ["--steps", str(steps)] if steps != head.Config.steps else []
    argv += ["--lr", f"{lr:g}"] if lr != head.Config.lr else []
    argv += ["--batch-size", str(batch)] if batch != head.Config.batch_size else []
    argv += ["--no-cache"] if no_cache else []
    argv += ["--past-actions"] if past_actions else []
    argv += ["--no-obs-mask"] if no_obs_mask else []
    argv += ["--zero-unsupervised"] if zero_unsupervised else []
    argv += ["--name", name] if name else []
    cfg = head.Config(task=task, history=history, seed=seed, past_tokens=past_tokens, regression=regression,
                      steps=steps, no_cache=no_cache, past_actions=past_actions, lr=lr, batch_size=batch,
                      no_obs_mask=no_obs_mask, zero_unsupervised=zero_unsupervised)
    c = history - 1 if past_tokens < 0 else past_tokens
    resolved = replace(cfg, past_tokens=c, future=data.FUTURE_TOKENS[history])
    return argv, name or head.variant_name(resolved), resolved


def budget_recipes(head_steps):
    """[(lr, steps)]: the main table's recipe first (head.py's lr, --head-steps), then each of BUDGETS."""
    return [(head.Config.lr, head_steps)] + [r for r in BUDGETS if r != (head.Config.lr, head_steps)]


def budget_name(task, kw, seed, lr, steps, head_steps):
    """A main-table row (kw) at another budget: h16_ptp_s0_lr1e-3_12000steps, h16_ptp_s0_5000steps; at the main
    recipe, the main table's own name (h16_ptp_s0)."""
    name = head_args(task, steps=head_steps, seed=seed, **kw)[1]
    if (lr, steps) == (head.Config.lr, head_steps):
        return name
    return name + ("" if lr == head.Config.lr else "_lr" + f"{lr:.0e}".replace("e-0", "e-")) + f"_{steps}steps"


class Plan:
    """The ordered jobs of the chosen experiments; shared jobs (the PTP h16 head) appear once."""

    def __init__(self, cfg: Config):
        self.cfg, self.jobs, self.evals, self.eval_key = cfg, {}, [], {}

    def add(self, job: Job):
        self.jobs.setdefault(job.key, job)
        return job.key

    def encoder(self, task, exp, runs=None):
        runs = runs or self.cfg.runs
        path, no_ptp = os.path.join(runs, task, "encoder.pt"), runs.endswith(ABLATION_RUNS)  # A.1's encoder

        def check():
            ck, demos = _load(path), data.demos_path(runs, task)
            want = encoder.Config(task=task, no_ptp=no_ptp, steps=self.cfg.encoder_steps)
            return bool(ck) and os.path.exists(demos) and ck.get("demos_hash") == cli.file_hash(demos) \
                and same_config(ck["config"], want)
        argv = ["encoder.py", "--task", task] + (["--no-ptp"] if no_ptp else [])
        argv += ["--steps", str(self.cfg.encoder_steps)] if self.cfg.encoder_steps != encoder.Config.steps else []
        argv += ["--runs", runs]
        return self.add(Job(f"{runs}/{task} encoder", argv, exp, [], check, path))

    def cache(self, task, exp, runs=None):
        import cache
        runs = runs or self.cfg.runs
        enc = self.encoder(task, exp, runs)
        return self.add(Job(f"{runs}/{task} cache", ["cache.py", "--task", task, "--runs", runs], exp, [enc],
                            lambda: os.path.exists(os.path.join(runs, task, "encoder.pt"))
                            and cache.check_cache(runs, task) is None))

    def head(self, task, exp, history, runs=None, **kw):
        runs = runs or self.cfg.runs
        kw.setdefault("batch", self.cfg.head_batch)
        argv, name, want = head_args(task, history, kw.pop("steps", self.cfg.head_steps), **kw)
        path = head_file(runs, task, name)
        deps = [self.encoder(task, exp, runs) if want.no_cache else self.cache(task, exp, runs)]

        def check():
            ck, enc = _load(path), os.path.join(runs, task, "encoder.pt")
            if not ck or not os.path.exists(enc) or ck.get("encoder_hash") != cli.file_hash(enc):
                return False
            return same_config(ck["config"], want)
        cost = want.steps * want.batch_size * (want.history + want.future)
        cost *= UNCACHED_STEP_COST if want.no_cache else 1
        return self.add(Job(f"{runs}/{task} head {name}", argv + ["--runs", runs], exp, deps, check, path, cost)), name

    def eval(self, task, exp, head_key_name, samples=1, select="ptp", chunk=8, corrupt="none", runs=None,
             sampler=DEFAULT_SAMPLER):
        runs = runs or self.cfg.runs
        head_key, name = head_key_name
        method, steps = sampler
        sampler_name = infer.sampler_name(method, steps)
        icfg = infer.Config(task=task, runs=runs, head=head_file(runs, task, name), samples=samples, select=select,
                            chunk=chunk, episodes=self.cfg.episodes, corrupt_history=corrupt, gifs=8,
                            method=method, denoise_steps=steps)
        stem = infer.output_stem(icfg, name)
        argv = ["infer.py", "--task", task, "--head", icfg.head, "--samples", str(samples)]
        argv += (["--select", select] if select != "ptp" else []) + (["--chunk", str(chunk)] if chunk != 8 else [])
        if sampler_name != infer.sampler_name(*DEFAULT_SAMPLER):
            argv += ["--method", method] + (["--denoise-steps", str(steps)] if method == "ddim" else [])
        argv += ["--corrupt-history", corrupt] if corrupt != "none" else []
        argv += ["--episodes", str(self.cfg.episodes), "--gifs", "8", "--runs", runs]

        def check():
            res = report.read_json(stem + ".json")
            if not res or not os.path.exists(icfg.head) or res.get("head_hash") != cli.file_hash(icfg.head):
                return False
            got = lambda k: res["config"].get(k, getattr(infer.Config, k))
            keys = ("samples", "select", "chunk", "episodes", "corrupt_history")
            same = all(got(k) == getattr(icfg, k) for k in keys)
            regression = res.get("head_config", {}).get("regression")   # a regression head has no sampler
            return same and (regression or infer.sampler_name(got("method"), got("denoise_steps")) == sampler_name)
        key = self.add(Job(f"{runs}/{task} eval {os.path.basename(stem)}", argv, exp, [head_key], check))
        self.evals.append(dict(task=task, exp=exp, name=name, samples=samples, select=select, chunk=chunk,
                               corrupt=corrupt, runs=runs, stem=stem, key=key, head_key=head_key,
                               sampler=sampler_name))
        self.eval_key[stem] = key
        return stem

    def predictability(self, task, exp, stems):
        files = [s + ".npz" for s in stems]
        out = os.path.join(self.cfg.runs, task, "predictability.json")

        def check():  # the rollouts by file name: their stored paths are spelled as on the command line that ran
            res = report.read_json(out)
            got = {os.path.basename(f): r for f, r in (res or {}).get("rollouts", {}).items()}
            names = {os.path.basename(f) for f in files}
            if not res or res.get("folds") != predictability.Config.folds or set(got) != names:
                return False
            return all(os.path.exists(f) and got[os.path.basename(f)]["hash"] == cli.file_hash(f) for f in files) \
                and res["expert"]["hash"] == cli.file_hash(data.demos_path(self.cfg.runs, task))
        deps = [self.eval_key[s] for s in stems]
        argv = ["predictability.py", "--task", task, "--rollouts", ",".join(files), "--out", out,
                "--runs", self.cfg.runs]
        self.add(Job(f"{self.cfg.runs}/{task} predictability", argv, exp, deps, check))


MAIN = [  # (label, head kwargs): the paper's Table 1 rows
    ("Diffusion PTP", dict(history=16)),
    ("Diffusion no-PTP", dict(history=16, past_tokens=0)),
    ("Diffusion no-history", dict(history=2)),
    ("Diffusion no-PTP, zeroed inputs", dict(history=16, past_tokens=0, zero_unsupervised=True)),  # our variant
    ("Regression PTP", dict(history=16, regression=True)),
    ("Regression no-PTP", dict(history=16, past_tokens=0, regression=True)),
    ("Regression no-history", dict(history=2, regression=True)),
]


def build_plan(cfg: Config, experiments, tasks) -> Plan:
    """Every job of the chosen experiments, in the order they should run (main first: it feeds the rest)."""
    p = Plan(cfg)
    for exp in EXPERIMENTS:
        if exp not in experiments:
            continue
        for task in tasks:
            if exp == "budget" and task not in BUDGET_TASKS:
                continue
            ptp16 = p.head(task, exp, 16)
            if exp == "main":
                for seed in range(cfg.seeds):
                    for label, kw in MAIN:
                        if cfg.family and not label.lower().startswith(cfg.family):
                            continue
                        p.eval(task, exp, p.head(task, exp, seed=seed, **kw))
            elif exp == "history":
                for h in (2, 4, 8, 16):
                    p.eval(task, exp, p.head(task, exp, h))
            elif exp == "diagnostic":  # the PTP and the no-PTP head, each with its history intact / corrupted
                for h in (ptp16, p.head(task, exp, 16, past_tokens=0)):
                    for mode in ("none", "shuffle", "truncate"):
                        p.eval(task, exp, h, corrupt=mode)
                p.eval(task, exp, p.head(task, exp, 2))
            elif exp == "verify":
                under = p.head(task, exp, 16, steps=UNDER_TRAINED_STEPS, name=f"h16_ptp_s0_{UNDER_TRAINED_STEPS}steps")
                for under_trained, chunk, sampler, budgets in VERIFY_SETTINGS:
                    for b in budgets:
                        for sel in ("ptp", "random") if b > 1 else ("ptp",):
                            p.eval(task, exp, under if under_trained else ptp16, samples=b, select=sel, chunk=chunk,
                                   sampler=sampler)
            elif exp == "predictability":
                stems = [p.eval(task, exp, p.head(task, exp, seed=0, **kw)) for _, kw in MAIN]
                stems.append(p.eval(task, exp, p.head(task, exp, 16, past_tokens=7)))  # c = half
                p.predictability(task, exp, stems)
            elif exp == "caching":
                for steps in CACHED_STEPS:
                    p.eval(task, exp, p.head(task, exp, 16, steps=steps, name=f"h16_ptp_s0_{steps}steps"))
                p.eval(task, exp, ptp16)
                for steps in UNCACHED_STEPS:
                    p.eval(task, exp, p.head(task, exp, 16, steps=steps, no_cache=True,
                                             name=f"h16_ptp_s0_nocache_{steps}steps"))
            elif exp == "ablations":
                abl = os.path.join(cfg.runs, ABLATION_RUNS)
                p.eval(task, exp, p.head(task, exp, 16, runs=abl), runs=abl)       # decoder-PTP
                for h in (ptp16, p.head(task, exp, 16, past_tokens=0)):            # full PTP, encoder-PTP
                    for chunk in (1, 8):
                        p.eval(task, exp, h, chunk=chunk)
                p.eval(task, exp, p.head(task, exp, 2), chunk=1)                   # A.2: short context, closed loop
                for c in (-1, 0):                                                  # A.3: + past actions
                    p.eval(task, exp, p.head(task, exp, 16, past_tokens=c, past_actions=True))
            elif exp == "budget":  # each diffusion row at the main recipe (shared with main) and at each of BUDGETS
                for _, kw in MAIN[:3]:  # the paper's diffusion rows
                    for seed in range(cfg.seeds):  # --seeds as in main; a row's seeds run one after another
                        for i, (lr, steps) in enumerate(budget_recipes(cfg.head_steps)):
                            name = budget_name(task, kw, seed, lr, steps, cfg.head_steps) if i else ""  # 0: main's
                            p.eval(task, exp, p.head(task, exp, steps=steps, lr=lr, seed=seed, name=name, **kw))
    return p


# ------------------------------------------------------------------------------------------- RUNNING
def job_argv(job: Job) -> list:
    """The stage command to run. A training job killed mid-run (Ctrl-C, SIGTERM) left its resumable state
    beside its artefact: continue from it (bit-identical to an uninterrupted run) instead of failing on it.
    A state made with other flags still fails, with train.load_resume's message saying what to delete."""
    if job.artefact and os.path.exists(train.resume_path_of(job.artefact)):
        return job.argv + ["--resume"]
    return job.argv


LOCK = "experiments.lock"  # runs/<this>: the pid of the experiments.py running jobs there


def _is_experiments(pid: int) -> bool:
    """Is `pid` a live experiments.py? (A dead pid, or one reused by another program, holds no lock.)"""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        pass  # alive, another user's
    try:
        return b"experiments.py" in open(f"/proc/{pid}/cmdline", "rb").read()
    except OSError:
        return True  # no /proc: trust the pid


def _age(path):
    """Seconds since path was last written (0 when it vanished meanwhile)."""
    try:
        return time.time() - os.path.getmtime(path)
    except FileNotFoundError:
        return 0.0


class run_lock:
    """One experiments.py runs jobs in a runs/ folder at a time. Two would both find the same heads missing and
    train each twice, overwriting one another's resumable state (it happened, in session 9). The lock file is
    made with O_EXCL (atomic); one left by a killed run whose pid is gone is taken over. --report and
    --dry-run write no artefact but the report, so they need no lock."""

    def __init__(self, runs):
        self.path = os.path.join(runs, LOCK)

    def __enter__(self):
        for _ in range(2):
            try:
                fd = os.open(self.path, os.O_CREAT | os.O_EXCL | os.O_WRONLY)
            except FileExistsError:
                try:
                    pid = int(open(self.path).read().strip() or 0)
                except (OSError, ValueError):
                    pid = 0
                if pid and _is_experiments(pid):
                    raise cli.UserError(f"another experiments.py (pid {pid}) is running jobs in "
                                        f"{os.path.dirname(self.path)}; wait for it, or stop it with `kill {pid}` "
                                        f"(its training jobs save their progress and resume on the next run)")
                if not pid and _age(self.path) < 10:  # no pid yet: its owner made it an instant ago, and writes now
                    raise cli.UserError(f"another experiments.py is starting in {os.path.dirname(self.path)} "
                                        f"({self.path} was just made); wait for it")
                try:
                    os.remove(self.path)  # stale: its owner is gone
                except FileNotFoundError:
                    pass  # another run removed the same stale lock first; O_EXCL decides which of us gets it
                continue
            with os.fdopen(fd, "w") as f:
                f.write(f"{os.getpid()}\n")
            return self
        raise cli.UserError(f"could not take the lock {self.path}; delete it if no experiments.py is running")

    def __exit__(self, *exc):
        try:
            os.remove(self.path)
        except FileNotFoundError:
            pass


def stop_jobs(running):
    """Pass a Ctrl-C / SIGTERM on to the running jobs and wait for them: a training job finishes its step and
    saves its resumable state (train.deferred_interrupt). Without this, killing experiments.py left its jobs
    training on as orphans, beside whatever ran next."""
    for proc, *_ in running.values():
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
    for k, (proc, t0, fh, log) in running.items():
        try:
            proc.wait(timeout=120)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
        fh.close()
        print(f"[{time.strftime('%H:%M:%S')}] stopped {k} (exit {proc.returncode}; log {log})", flush=True)


def _raise_interrupt(signum, frame):
    raise KeyboardInterrupt


def log_path(runs, key):
    """runs/logs/<job key, with / and spaces as _>.log: where a job's own output goes."""
    return os.path.join(runs, "logs", key.replace("/", "_").replace(" ", "_") + ".log")


def run_jobs(cfg: Config, plan: Plan, ledger_path: str) -> list:
    """Run the pending jobs, cfg.jobs at a time, in plan order as their dependencies finish. -> failed keys.
    Ctrl-C or SIGTERM stops the running jobs too (each saves its progress) before experiments.py exits."""
    pending = [k for k, j in plan.jobs.items() if not j.check()]
    print(f"{len(plan.jobs)} jobs planned, {len(plan.jobs) - len(pending)} already done, {len(pending)} to run")
    below = {k: dependents(plan, k) for k in plan.jobs}  # every job downstream of k
    downstream = set().union(*(below[k] for k in pending)) - set(pending)
    if downstream:
        print(f"  {len(downstream)} of the done jobs take an input that is redone: each is checked again after it")
    if cfg.dry_run:
        for k in pending:
            print(f"  [{plan.jobs[k].experiment}] {plan.jobs[k].command}")
        return []
    threads = cfg.threads or max(1, (os.cpu_count() or 2) // cfg.jobs)
    env = {**os.environ, "OMP_NUM_THREADS": str(threads), "LP_NUM_THREADS": str(threads),
           "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    running, failed, done_keys, t_start = {}, [], set(plan.jobs) - set(pending), time.time()
    waiting = {k: len(below[k]) for k in plan.jobs}
    os.makedirs(os.path.join(cfg.runs, "logs"), exist_ok=True)
    n_done = 0
    old_term = signal.signal(signal.SIGTERM, _raise_interrupt)  # SIGTERM as Ctrl-C: both reach stop_jobs
    try:
        while pending or running:
            for k in [k for k in pending if any(d in failed for d in plan.jobs[k].deps)]:
                pending.remove(k)
                failed.append(k)
                print(f"skip {k}: an input failed")
            ready = start_order(plan, [k for k in pending if all(d in done_keys for d in plan.jobs[k].deps)], waiting)
            while ready and len(running) < cfg.jobs:
                k = ready.pop(0)
                pending.remove(k)
                job = plan.jobs[k]
                log = log_path(cfg.runs, k)
                fh = open(log, "w")
                argv = job_argv(job)
                # a session of its own: a terminal's Ctrl-C reaches experiments.py alone, which passes ONE SIGTERM on
                # (stop_jobs); a second signal would make a training job quit without saving its last steps
                proc = subprocess.Popen([sys.executable, *argv], stdout=fh, stderr=subprocess.STDOUT, env=env,
                                        start_new_session=True)
                running[k] = (proc, time.time(), fh, log)
                how = "resume" if argv != job.argv else "start "
                print(f"[{time.strftime('%H:%M:%S')}] {how} {job.command}  (log {log})", flush=True)
            time.sleep(0.5)
            for k, (proc, t0, fh, log) in list(running.items()):
                if proc.poll() is None:
                    continue
                fh.close()
                del running[k]
                seconds, job = time.time() - t0, plan.jobs[k]
                ok = proc.returncode == 0 and job.check()
                (done_keys.add if ok else failed.append)(k)
                redo = redo_after(plan, k, done_keys) if ok else []  # its new artefact may make a done job stale
                if redo:
                    queued = set(pending) | set(redo)
                    pending = [j for j in plan.jobs if j in queued]  # back in the queue, in plan order
                n_done += 1
                record(ledger_path, "jobs", {k: {"command": job.command, "experiment": job.experiment,
                                                 "seconds": round(seconds, 1), "returncode": proc.returncode,
                                                 "threads": threads, "parallel_jobs": cfg.jobs,
                                                 "finished": time.strftime("%Y-%m-%d %H:%M:%S")}})
                left = len(pending) + len(running)
                print(f"[{time.strftime('%H:%M:%S')}] {'done' if ok else 'FAILED'} {job.command} in {seconds:.0f} s "
                      f"({n_done} finished, {left} left, {(time.time() - t_start) / 60:.1f} min so far)"
                      + ("" if ok else f": see {log}"), flush=True)
    except KeyboardInterrupt:
        stop_jobs(running)
        raise
    finally:
        signal.signal(signal.SIGTERM, old_term)
    record(ledger_path, "sessions", [{"finished": time.strftime("%Y-%m-%d %H:%M:%S"),
                                      "wall_seconds": round(time.time() - t_start, 1),
                                      "experiments": sorted({plan.jobs[k].experiment for k in plan.jobs}),
                                      "jobs_run": n_done, "failed": failed, "parallel_jobs": cfg.jobs,
                                      "argv": sys.argv[1:]}])
    return failed


def record(ledger_path, section, entries):
    """Add entries to runs/experiments.json, re-reading it first: another experiments.py may be writing too."""
    ledger = report.read_json(ledger_path) or {"jobs": {}, "sessions": []}
    if section == "jobs":
        ledger["jobs"].update(entries)
    else:
        ledger["sessions"] += entries
    cli.atomic_write_bytes(ledger_path, json.dumps(ledger, indent=1).encode())


def start_order(plan, ready, waiting):
    """Which ready job to start first. Jobs that train nothing (a cache, an evaluation: seconds) go before
    any training job, so a number appears as soon as its head is trained and a killed run keeps it; the
    training jobs then go by how many jobs wait for them (an encoder unblocks its task's every job), then
    the costliest first (an h16 head before an h2 one: a run that saves its short jobs for last ends with
    them side by side, not with one long job and an idle core), then in plan order. Without the first
    rule `--seeds 3` would train every head before the first evaluation."""
    return sorted(ready, key=lambda k: (bool(plan.jobs[k].artefact), -waiting[k], -plan.jobs[k].cost))  # stable


def redo_after(plan, key, done_keys):
    """After `key` made a new artefact: the jobs that take it as an input and counted as done, but whose check
    now fails, leave done_keys. -> their keys. PITFALL: a check compares a job's artefact with its inputs as they
    are on disk, so when a run starts, an evaluation of a head that is about to be retrained (at another
    --head-steps, say) passes against the OLD head. Checked again once the head is new, it fails and reruns.
    A rebuilt cache, deterministic, leaves the heads on it done."""
    redo = [d for d in plan.jobs if key in plan.jobs[d].deps and d in done_keys and not plan.jobs[d].check()]
    done_keys.difference_update(redo)
    return redo


def dependents(plan, key):
    """Every job that waits, directly or not, for `key`."""
    out, todo = set(), [key]
    while todo:
        k = todo.pop()
        for other, job in plan.jobs.items():
            if k in job.deps and other not in out:
                out.add(other)
                todo.append(other)
    return out


def parse_list(value, allowed, flag):
    items = [v for v in value.split(",") if v] or list(allowed)
    for v in items:
        if v not in allowed:
            raise cli.UserError(f"{flag}: unknown {v!r}; choose from {', '.join(allowed)}")
    return items


def canonical_runs(folder):
    """One spelling per folder (`runs`, `./runs/` and its absolute path -> `runs`), relative when it lies under the
    working directory. Job keys start with it and the ledger is keyed by them, so a report run with another
    spelling of the same --runs still finds each job's wall time (it did not, before session 16)."""
    rel = os.path.relpath(folder)
    return os.path.abspath(folder) if rel == ".." or rel.startswith(".." + os.sep) else rel


def main(cfg: Config):
    cfg = replace(cfg, runs=canonical_runs(cfg.runs))
    experiments, tasks = parse_list(cfg.only, EXPERIMENTS, "--only"), parse_list(cfg.task, TASKS, "--task")
    cli.check_range("--seeds", cfg.seeds, 1, 10)
    if cfg.family not in ("", "diffusion", "regression"):
        raise cli.UserError(f"--family: expected diffusion or regression, got {cfg.family!r}")
    cli.check_range("--episodes", cfg.episodes, 1, 10_000)
    cli.check_range("--jobs", cfg.jobs, 1, 16)
    cli.check_range("--threads", cfg.threads, 0, 64)
    cli.check_range("--head-steps", cfg.head_steps, 1)
    cli.check_range("--head-batch", cfg.head_batch, 1)
    cli.check_range("--encoder-steps", cfg.encoder_steps, 1)
    cli.check_writable(cfg.runs)
    ledger_path = os.path.join(cfg.runs, "experiments.json")
    failed = []
    if cfg.dry_run:
        run_jobs(cfg, build_plan(cfg, experiments, tasks), ledger_path)
        return
    if not cfg.report:
        with run_lock(cfg.runs):
            failed = run_jobs(cfg, build_plan(cfg, experiments, tasks), ledger_path)
    # the report shows every experiment and at least the paper's 3 seeds: what is missing says so
    full = build_plan(replace(cfg, seeds=max(cfg.seeds, REPORT_SEEDS), family=""), EXPERIMENTS, TASKS)
    path = report.write(cfg, full, ledger_path)
    print(f"report -> {path}")
    if failed:
        raise cli.UserError(f"{len(failed)} job(s) failed: {', '.join(failed)}; their logs are in "
                             f"{os.path.join(cfg.runs, 'logs')}")


if __name__ == "__main__":
    cli.run_main(main, cli.parse_config(Config))
