"""The experiments as jobs: what each one trains and evaluates, and when a job counts as done.

Every job is one command of a top-level stage (encoder.py, cache.py, head.py, infer.py,
predictability.py), so the report can show the exact command behind each number. A job's check passes
when its artefact exists and is linked to its inputs by hash (a head trained on the current encoder
with the same flags; an evaluation of the current head file with the same flags). experiments.py runs
the plan, report.py reads it; both import these definitions, so they live apart from either.
"""
from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass, field, fields, replace

import torch

import cache
import cli
import data
import encoder
import head
import infer
import predictability

UNCACHED_STEP_COST = 15  # an h16 --no-cache step costs about 15 cached ones (bench.py measures it): so start_order
#                          starts the long uncached heads first, not last beside an idle core
EXPERIMENTS = ("main", "history", "diagnostic", "verify", "predictability", "caching", "ablations", "budget",
               "scale")
TASKS = ("lh_aloha", "lh_square", "square")
VARIANT_TASKS = ("lh_aloha_region",)  # run when named with --task, and for the main table only: the paper code's
                                     # lh_aloha, beside the paper's three tasks, not one of them
SAMPLES = (1, 3, 5, 10)              # verification budgets
UNDER_TRAINED_STEPS = 1000           # the "under-trained checkpoint" of the verification experiment
DEFAULT_SAMPLER = (infer.Config.method, infer.Config.denoise_steps)   # infer.py's: DDPM in all 100 steps
CLOSED_LOOP_SAMPLER = ("ddim", 10)   # verify's closed-loop evals sample with DDIM in 10 steps instead: chunk 1
                                     # queries the policy 8x as often and B = 10 denoises 10 candidates a query;
                                     # DDPM's 100 steps would make each of those queries 10x dearer again
UNDER_TRAINED = f"h16_ptp_s0_{UNDER_TRAINED_STEPS}steps"
VERIFY_SETTINGS = (  # verify's evals, in the report's order: (label, head, chunk, sampler, budgets B)
    ("closed loop", "h16_ptp_s0", 1, CLOSED_LOOP_SAMPLER, SAMPLES),
    ("closed loop, no obs mask", "h16_ptp_nomask_s0", 1, CLOSED_LOOP_SAMPLER, SAMPLES),  # head.py --no-obs-mask
    ("under-trained", UNDER_TRAINED, 8, DEFAULT_SAMPLER, SAMPLES))
VERIFY_SEEDED = ("h16_ptp_s0", "h16_ptp_nomask_s0")  # the closed-loop pair takes --seeds (seed N: _sN); the
                                     # under-trained head stays seed 0's
CACHED_STEPS = (300, 1000, 2000, 3000)  # caching curve: shorter cached runs (+ the main 4000-step head) ...
UNCACHED_STEPS = (150, 300)          # ... against uncached runs of comparable wall-clock time (300: in both)
REPORT_SEEDS = 3                     # the main table shows every training seed 0..2 that exists (paper: 3)
ABLATION_RUNS = "ablation_encoder_noptp"  # runs/<this>/<task>/: an encoder trained WITHOUT PTP, and its heads
BUDGETS = ((1e-3, 6000), (1e-3, 12000))  # budget: other (lr, steps) recipes for each diffusion row: a lower lr
                                     # at more steps, to see whether longer training changes the ranking
BUDGET_TASKS = ("lh_aloha", "lh_square")  # where the 0.90 bar applies
SCALE_DECODER = {"width": 128, "layers": 4}  # scale: 5x head.py's decoder in parameters, a step up a CPU can
                                     # still train; the paper's code has width 256 x 8 layers (9M)
SCALE_DEMOS = {"lh_aloha": 50, "lh_square": 0}  # the paper's demo counts (LH ALOHA 50, LH Square 100 = all of ours)
SCALE_NUISANCE = 64                  # scale: a richer observation, 64 task-free features per frame (--nuisance)
SCALE_DROPOUT = 0.3                  # scale: the dropout of the paper's code in every decoder layer (p_drop_attn)
ENCODER_DROPOUT_RUNS = "scale_encoder_dropout"  # runs/<this>/<task>/: a stage-1 encoder with SCALE_DROPOUT, its heads
OWN_ENCODERS = {ABLATION_RUNS: {"no_ptp": True},  # such a folder -> the encoder.Config fields its encoder changes
                ENCODER_DROPOUT_RUNS: {"dropout": SCALE_DROPOUT}}


@dataclass
class Config:
    """Train what is missing, evaluate, and write docs/results.md with figures."""
    only: str = field(default="", metadata={"help": f"comma-separated experiments (default all): {', '.join(EXPERIMENTS)}"})
    task: str = field(default="", metadata={"help": f"comma-separated tasks (default all): {', '.join(TASKS)}; "
                                                  f"or, for the main table only, {', '.join(VARIANT_TASKS)}"})
    seeds: int = field(default=1, metadata={"help": "training seeds of the main table's heads, of the budget rows, "
                                                    "of the diagnostic's hidden-proprio pair, of the ablations' "
                                                    "past-action pair, of the verification's closed-loop pair "
                                                    "and of the scale pairs (paper: 3)"})
    family: str = field(default="", metadata={"help": "main table: train only the 'diffusion' or the 'regression' "
                                                      "rows (default both)"})
    rows: str = field(default="", metadata={"help": "main table and scale: train only these comma-separated rows, "
                                                    "by their heads' names without the seed (e.g. h16_ptp,h16_noptp "
                                                    "or h16_noptp_nz64; default all)"})
    episodes: int = field(default=50, metadata={"help": "held-out episodes per evaluation (the same seeds for all)"})
    gifs: int = field(default=8, metadata={"help": "GIFs of the first N episodes of each evaluation"})
    jobs: int = field(default=2, metadata={"help": "jobs run side by side (each gets cores/jobs threads)"})
    threads: int = field(default=0, metadata={"help": "torch threads per job (0: cores/jobs; 1 beside another run)"})
    runs: str = field(default="runs", metadata={"help": "root folder of all artefacts"})
    head_steps: int = field(default=head.Config.steps, metadata={"help": "optimiser steps of every full-length head (head.py's default)"})
    head_batch: int = field(default=head.Config.batch_size, metadata={"help": "samples per step of every head (head.py's default)"})
    encoder_steps: int = field(default=encoder.Config.steps, metadata={"help": "optimiser steps of every encoder (encoder.py's default)"})
    docs: str = field(default="", metadata={"help": "folder of results.md and its figures (default: the "
                                                    "repository's docs/)"})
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


def read_json(path):
    """The JSON at path, or None when it is missing or unreadable (a job not run yet, or killed mid-write)."""
    try:
        with open(path) as fh:
            return json.load(fh)
    except (OSError, ValueError):
        return None


def load_checkpoint(path):
    """A torch checkpoint as a dict, or None when it is absent or unreadable (a job's check then fails)."""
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
              name="", lr=head.Config.lr, batch=head.Config.batch_size, no_obs_mask=False, zero_unsupervised=False,
              hide_past_proprio=False, width=head.Config.width, layers=head.Config.layers, episodes=0, nuisance=0,
              dropout=head.Config.dropout):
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
    argv += ["--hide-past-proprio"] if hide_past_proprio else []
    argv += ["--width", str(width)] if width != head.Config.width else []
    argv += ["--layers", str(layers)] if layers != head.Config.layers else []
    argv += ["--episodes", str(episodes)] if episodes else []
    argv += ["--nuisance", str(nuisance)] if nuisance else []
    argv += ["--dropout", f"{dropout:g}"] if dropout != head.Config.dropout else []
    argv += ["--name", name] if name else []
    cfg = head.Config(task=task, history=history, seed=seed, past_tokens=past_tokens, regression=regression,
                      steps=steps, no_cache=no_cache, past_actions=past_actions, lr=lr, batch_size=batch,
                      no_obs_mask=no_obs_mask, zero_unsupervised=zero_unsupervised, hide_past_proprio=hide_past_proprio,
                      width=width, layers=layers, episodes=episodes, nuisance=nuisance, dropout=dropout)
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
        path = os.path.join(runs, task, "encoder.pt")
        own = OWN_ENCODERS.get(os.path.basename(os.path.normpath(runs)), {})  # A.1's encoder, scale's

        def check():
            ck, demos = load_checkpoint(path), data.demos_path(runs, task)
            want = encoder.Config(task=task, steps=self.cfg.encoder_steps, **own)
            return bool(ck) and os.path.exists(demos) and ck.get("demos_hash") == cli.file_hash(demos) \
                and same_config(ck["config"], want)
        argv = ["encoder.py", "--task", task]
        for k, v in own.items():  # a switch, or a flag and its value
            argv += ["--" + k.replace("_", "-")] + ([] if v is True else [f"{v:g}"])
        argv += ["--steps", str(self.cfg.encoder_steps)] if self.cfg.encoder_steps != encoder.Config.steps else []
        argv += ["--runs", runs]
        return self.add(Job(f"{runs}/{task} encoder", argv, exp, [], check, path))

    def cache(self, task, exp, runs=None):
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
            ck, enc = load_checkpoint(path), os.path.join(runs, task, "encoder.pt")
            if not ck or not os.path.exists(enc) or ck.get("encoder_hash") != cli.file_hash(enc):
                return False
            return same_config(ck["config"], want)
        cost = want.steps * want.batch_size * (want.history + want.future) * want.width ** 2 * want.layers
        cost *= UNCACHED_STEP_COST if want.no_cache else 1
        return self.add(Job(f"{runs}/{task} head {name}", argv + ["--runs", runs], exp, deps, check, path, cost)), name

    def eval(self, task, exp, head_key_name, samples=1, select="ptp", chunk=8, corrupt="none", runs=None,
             sampler=DEFAULT_SAMPLER):
        runs = runs or self.cfg.runs
        head_key, name = head_key_name
        method, steps = sampler
        sampler_name = infer.sampler_name(method, steps)
        icfg = infer.Config(task=task, runs=runs, head=head_file(runs, task, name), samples=samples, select=select,
                            chunk=chunk, episodes=self.cfg.episodes, corrupt_history=corrupt, gifs=self.cfg.gifs,
                            method=method, denoise_steps=steps)
        stem = infer.output_stem(icfg, name)
        argv = ["infer.py", "--task", task, "--head", icfg.head, "--samples", str(samples)]
        argv += (["--select", select] if select != "ptp" else []) + (["--chunk", str(chunk)] if chunk != 8 else [])
        if sampler_name != infer.sampler_name(*DEFAULT_SAMPLER):
            argv += ["--method", method] + (["--denoise-steps", str(steps)] if method == "ddim" else [])
        argv += ["--corrupt-history", corrupt] if corrupt != "none" else []
        argv += ["--episodes", str(self.cfg.episodes), "--gifs", str(self.cfg.gifs), "--runs", runs]

        def check():
            res = read_json(stem + ".json")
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

        def check():
            res = read_json(out)
            return bool(res) and res.get("folds") == predictability.Config.folds and \
                predictability_current(res, self.cfg.runs, task, files)
        deps = [self.eval_key[s] for s in stems]
        argv = ["predictability.py", "--task", task, "--rollouts", ",".join(files), "--out", out,
                "--runs", self.cfg.runs]
        self.add(Job(f"{self.cfg.runs}/{task} predictability", argv, exp, deps, check))


def predictability_current(res, runs, task, files) -> bool:
    """Did predictability.py write res (its JSON) from exactly these rollout files as they are now, and from the
    task's demos as they are now? Stored rollouts are matched by file name: their paths are spelled as on the
    command line that ran."""
    got = {os.path.basename(f): r for f, r in res.get("rollouts", {}).items()}
    if set(got) != {os.path.basename(f) for f in files}:
        return False
    return all(os.path.exists(f) and got[os.path.basename(f)]["hash"] == cli.file_hash(f) for f in files) \
        and res["expert"]["hash"] == cli.file_hash(data.demos_path(runs, task))


MAIN = [  # (label, head kwargs): the paper's Table 1 rows
    ("Diffusion PTP", dict(history=16)),
    ("Diffusion no-PTP", dict(history=16, past_tokens=0)),
    ("Diffusion no-history", dict(history=2)),
    ("Diffusion no-PTP, zeroed inputs", dict(history=16, past_tokens=0, zero_unsupervised=True)),  # our variant
    ("Regression PTP", dict(history=16, regression=True)),
    ("Regression no-PTP", dict(history=16, past_tokens=0, regression=True)),
    ("Regression no-history", dict(history=2, regression=True)),
]


def main_row_name(task, kw):
    """A main-table row's name, as --rows spells it: its head's name without the seed (h16_noptp_zeroin)."""
    return head_args(task, steps=head.Config.steps, **kw)[1].rsplit("_s0", 1)[0]


def build_plan(cfg: Config, experiments, tasks) -> Plan:
    """Every job of the chosen experiments, in the order they should run (main first: it feeds the rest)."""
    p = Plan(cfg)
    for exp in EXPERIMENTS:
        if exp not in experiments:
            continue
        for task in tasks:
            if exp in ("budget", "scale") and task not in BUDGET_TASKS or exp != "main" and task in VARIANT_TASKS:
                continue
            ptp16 = None if exp in ("main", "scale") else p.head(task, exp, 16)  # main adds it as its first row
            if exp == "main":                                         # with --family regression
                for seed in range(cfg.seeds):
                    for label, kw in MAIN:
                        if cfg.family and not label.lower().startswith(cfg.family):
                            continue
                        if cfg.rows and main_row_name(task, kw) not in cfg.rows.split(","):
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
                for seed in range(cfg.seeds):  # --seeds as in main, for the pair trained with the past proprio
                    for c in (-1, 0):          # hidden: the memory must come from the frames
                        p.eval(task, exp, p.head(task, exp, 16, past_tokens=c, hide_past_proprio=True, seed=seed))
            elif exp == "verify":
                heads = {"h16_ptp_s0": {}, "h16_ptp_nomask_s0": dict(no_obs_mask=True),  # name -> head kwargs
                         UNDER_TRAINED: dict(steps=UNDER_TRAINED_STEPS, name=UNDER_TRAINED)}
                for _, name, chunk, sampler, budgets in VERIFY_SETTINGS:
                    for seed in range(cfg.seeds if name in VERIFY_SEEDED else 1):
                        h = p.head(task, exp, 16, seed=seed, **heads[name])
                        for b in budgets:
                            for sel in ("ptp", "random") if b > 1 else ("ptp",):
                                p.eval(task, exp, h, samples=b, select=sel, chunk=chunk, sampler=sampler)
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
                for seed in range(cfg.seeds):  # --seeds as in main, for A.3's pair (+ past actions) and the two
                    for c in (-1, 0):          # main-table heads it is set against (seed 0's are above)
                        p.eval(task, exp, p.head(task, exp, 16, past_tokens=c, past_actions=True, seed=seed))
                        if seed:
                            p.eval(task, exp, p.head(task, exp, 16, past_tokens=c, seed=seed))
            elif exp == "budget":  # each diffusion row at the main recipe (shared with main) and at each of BUDGETS
                for _, kw in MAIN[:3]:  # the paper's diffusion rows
                    for seed in range(cfg.seeds):  # --seeds as in main; a row's seeds run one after another
                        for i, (lr, steps) in enumerate(budget_recipes(cfg.head_steps)):
                            name = budget_name(task, kw, seed, lr, steps, cfg.head_steps) if i else ""  # 0: main's
                            p.eval(task, exp, p.head(task, exp, steps=steps, lr=lr, seed=seed, name=name, **kw))
            elif exp == "scale":  # the PTP / no-PTP pair nearer the paper's size, each setting of scale_settings
                for seed in range(cfg.seeds):
                    for kw, folder in scale_rows(task, cfg.rows):
                        runs = os.path.join(cfg.runs, folder) if folder else None  # None: the task's own
                        p.eval(task, exp, p.head(task, exp, seed=seed, runs=runs, **kw), runs=runs)
    return p


def scale_rows(task, rows=""):
    """[(head_args keywords, runs subfolder or "")] of each scale head (PTP, then no-PTP, per setting); with rows
    (--rows), only those whose scale_row_name is listed (h16_noptp_nz64, scale_encoder_dropout/h16_ptp)."""
    out = [({"history": 16, "past_tokens": c, **kw}, folder) for _, kw, folder in scale_settings(task) for c in (-1, 0)]
    return [(kw, folder) for kw, folder in out if not rows or scale_row_name(task, kw, folder) in rows.split(",")]


def scale_row_name(task, kw, folder):
    """A scale head's name without the seed, as --rows spells it, behind its runs subfolder if it has one."""
    return (folder + "/" if folder else "") + main_row_name(task, kw)


def scale_settings(task):
    """[(label, head_args keywords, runs subfolder or "")] of the scale experiment: the larger decoder on the
    paper's demo count; the default decoder on all demos with SCALE_NUISANCE nuisance features per frame; where
    the paper's demo count is not ours, the default decoder on it, which tells the larger decoder's two changes
    apart; the default decoder with the paper's dropout; and the default decoder on an encoder trained with it
    (in runs/ENCODER_DROPOUT_RUNS/, the paper's code has it in stage 1 too)."""
    n, size = SCALE_DEMOS[task], f"width {head.Config.width}, {head.Config.layers} layers"
    out = [(f"width {SCALE_DECODER['width']}, {SCALE_DECODER['layers']} layers, {n or 'all'} demos",
            {**SCALE_DECODER, "episodes": n}, "")]
    out += [(f"{size}, all demos, {SCALE_NUISANCE} nuisance features", {"nuisance": SCALE_NUISANCE}, "")]
    out += [(f"{size}, {n} demos", {"episodes": n}, "")] if n else []
    out += [(f"{size}, all demos, dropout {SCALE_DROPOUT:g}", {"dropout": SCALE_DROPOUT}, "")]
    return out + [(f"{size}, all demos, encoder dropout {SCALE_DROPOUT:g}", {}, ENCODER_DROPOUT_RUNS)]


def canonical_runs(folder):
    """One spelling per folder (`runs`, `./runs/` and its absolute path -> `runs`), relative when it lies under the
    working directory. Job keys start with it and the ledger is keyed by them, so a report run with another
    spelling of the same --runs still finds each job's wall time."""
    rel = os.path.relpath(folder)
    return os.path.abspath(folder) if rel == ".." or rel.startswith(".." + os.sep) else rel


def parse_list(value, allowed, flag, default=None):
    """A comma-separated flag -> its items, each one of allowed (empty: default, else all of allowed)."""
    items = [v for v in value.split(",") if v] or list(allowed if default is None else default)
    for v in items:
        if v not in allowed:
            raise cli.UserError(f"{flag}: unknown {v!r}; choose from {', '.join(allowed)}")
    return items


def check_plan_flags(cfg):
    """The flags that shape the plan, checked before anything is read or run (experiments.py and report.py)."""
    cli.check_range("--seeds", cfg.seeds, 1, 10)
    cli.check_range("--episodes", cfg.episodes, 1, 10_000)
    cli.check_range("--gifs", cfg.gifs, 0)
    cli.check_range("--head-steps", cfg.head_steps, 1)
    cli.check_range("--head-batch", cfg.head_batch, 1)
    cli.check_range("--encoder-steps", cfg.encoder_steps, 1)
