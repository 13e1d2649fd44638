"""The shared runner of the experiments: what a job is, the plan's job builders, and when a job counts as done.

Every job is one command of a top-level stage (encoder.py, cache.py, head.py, infer.py,
predictability.py), so the report can show the exact command behind each number. A job's check passes
when its artefact exists and is linked to its inputs by hash (a head trained on the current encoder
with the same flags; an evaluation of the current head file with the same flags). A stage's command is
generated from its own Config (config_argv): a new head.py flag reaches every head's command by itself.

Each experiment is one module, repro/exp_<name>.py: its constants, its plan(p, task) (the jobs it adds for
a task, through the Plan's builders below) and its report sections. modules() finds them (the registry is
the folder: one file, one experiment) and orders them by their first section's place in the document, which
is also the order the plan adds their jobs in (main first: it feeds the rest). experiments.py runs the plan,
report.py (with render.py) reads it. What two experiments share lives here, never in one of them. A new
experiment is a new file, repro/exp_<name>.py, with NAME, PLAN_TASKS, plan(p, task) and SECTIONS ((place in
the document, how its heading starts, its writer), ...): nothing else changes.
"""
from __future__ import annotations

import functools
import glob
import importlib
import os
from dataclasses import MISSING, dataclass, field, fields, replace

import torch

import cache
import cli
import data
import encoder
import head
import infer
import predictability
from repro import records
from repro.records import read_json, same_config, same_eval

UNCACHED_STEP_COST = 15  # an h16 --no-cache step costs about 15 cached ones (bench.py measures it): so start_order
#                          starts the long uncached heads first, not last beside an idle core
RECORDS_HELP = ("folder of the records (default: the committed docs/records/ for --runs runs, else "
                "<runs>/records/)")
TASKS = ("lh_aloha", "lh_square", "square")
VARIANT_TASKS = ("lh_aloha_region",)  # run when named with --task, and for the main table only: the paper code's
                                     # lh_aloha, beside the paper's three tasks, not one of them
DEFAULT_SAMPLER = (infer.Config.method, infer.Config.denoise_steps)   # infer.py's: DDPM in all 100 steps
CLOSED_LOOP_SAMPLER = ("ddim", 10)   # verify's closed-loop evals sample with DDIM in 10 steps instead: chunk 1
                                     # queries the policy 8x as often and B = 10 denoises 10 candidates a query;
                                     # DDPM's 100 steps would make each of those queries 10x dearer again
                                     # (section 6 sets ablations' chunk 1 beside verify's)
REPORT_SEEDS = 3                     # the main table shows every training seed 0..2 that exists (paper: 3)
ABLATION_RUNS = "ablation_encoder_noptp"  # runs/<this>/<task>/: an encoder trained WITHOUT PTP, and its heads
BUDGET_TASKS = ("lh_aloha", "lh_square")  # where the 0.90 bar applies: the budget and the scale experiments'
SCALE_DROPOUT = 0.3                  # scale: the dropout of the paper's code in every decoder layer (p_drop_attn);
                                     # bench.py's dropout lever too
ENCODER_DROPOUT_RUNS = "scale_encoder_dropout"  # runs/<this>/<task>/: a stage-1 encoder with SCALE_DROPOUT, its heads
OWN_ENCODERS = {ABLATION_RUNS: {"no_ptp": True},  # such a folder -> the encoder.Config fields its encoder changes
                ENCODER_DROPOUT_RUNS: {"dropout": SCALE_DROPOUT}}  # ("step_fraction": of --encoder-steps)
RECIPE_ENCODERS = {"today": {},  # performance: the quickstart's stage 1 as it is, and two levers on it
                   "enc_b64": {"step_fraction": 0.5, "batch_size": 2 * encoder.Config.batch_size},  # same samples seen
                   "enc_half": {"step_fraction": 0.5}}
RECIPE_SEEDS = 3  # encoder seeds of each, today's recipe included: its pairs never touch the main table's files
VERIFY_RUNS = "verify"  # verification's folder (under --runs): its own encoder and heads, apart from main's
VERIFY_MODES_RUNS = "verify_modes"  # verification's several-mode demos, their encoder and heads
OWN_DEMOS = {VERIFY_MODES_RUNS: {"styles": 2}}  # such a folder -> the data.DataConfig fields its demos change


def recipe_runs(lever: str, seed: int) -> str:
    """The folder name (under --runs) of a performance encoder: recipe_enc_b64_e1, recipe_today_e0."""
    return f"recipe_{lever}_e{seed}"


OWN_ENCODERS.update({recipe_runs(k, s): {**v, "seed": s} for k, v in RECIPE_ENCODERS.items()
                     for s in range(RECIPE_SEEDS)})
MAIN = [  # (label, head.Config fields): the paper's Table 1 rows, main's; predictability and budget use them too
    ("Diffusion PTP", dict(history=16)),
    ("Diffusion no-PTP", dict(history=16, past_tokens=0)),
    ("Diffusion no-history", dict(history=2)),
    ("Diffusion no-PTP, zeroed inputs", dict(history=16, past_tokens=0, zero_unsupervised=True)),  # our variant
    ("Regression PTP", dict(history=16, regression=True)),
    ("Regression no-PTP", dict(history=16, past_tokens=0, regression=True)),
    ("Regression no-history", dict(history=2, regression=True)),
]


EXPERIMENT_FILES = sorted(os.path.basename(f)[len("exp_"):-len(".py")]  # every repro/exp_<name>.py
                          for f in glob.glob(os.path.join(os.path.dirname(os.path.abspath(__file__)), "exp_*.py")))


@functools.lru_cache(maxsize=None)
def modules() -> tuple:
    """The experiment modules, in the order of their first sections in the document (imported when first asked
    for, not with this module: each of them imports this one)."""
    found = [importlib.import_module(f"repro.exp_{name}") for name in EXPERIMENT_FILES]
    return tuple(sorted(found, key=lambda exp: exp.SECTIONS[0][0]))


def __getattr__(name):  # jobs.EXPERIMENTS: the experiments' names in modules()' order, found when first asked for
    if name == "EXPERIMENTS":
        return tuple(exp.NAME for exp in modules())
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


@dataclass
class Config:
    """Train what is missing, evaluate, and write docs/results.md with figures."""
    only: str = field(default="", metadata={"help": f"comma-separated experiments (default all): {', '.join(EXPERIMENT_FILES)}"})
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
    records: str = field(default="", metadata={"help": RECORDS_HELP})
    report: bool = field(default=False, metadata={"help": "only write the report from the records"})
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
    config: object = None    # the stage's Config its argv was generated from (a head's, an evaluation's)
    want: object = None      # the config its check wants the artefact made with (a head's as head.py resolves it)
    output: str = ""         # the file it writes that records.py records (a model, an eval's or a measure's JSON)

    @property
    def command(self):
        return "python " + " ".join(self.argv)

    @property
    def kind(self) -> str:
        """What it runs: encoder, cache, head, eval (infer.py) or predictability."""
        stage = self.argv[0][:-len(".py")] if self.argv and self.argv[0].endswith(".py") else ""
        return "eval" if stage == "infer" else stage


def load_checkpoint(path):
    """A torch checkpoint as a dict, or None when it is absent or unreadable (a job's check then fails)."""
    try:
        return torch.load(path, map_location="cpu", weights_only=False)
    except Exception:
        return None




def head_file(runs, task, name):
    return os.path.join(runs, task, f"head_{name}.pt")


def config_argv(script, cfg, order=(), last=(), always=()) -> list:
    """[script, --flag value, ...]: the command that runs a stage with the dataclass cfg (its Config), read back
    by cli.parse_config. A field is spelled when its value differs from the dataclass default, or is in always:
    `--field-name value`, a bool as a bare switch, a float by :g. The fields of order first, in that order, then
    the others in the dataclass's, then those of last (a name the dataclass lacks is passed over)."""
    fs = {f.name: f for f in fields(cfg)}
    argv = [script]
    for n in (*order, *(n for n in fs if n not in order and n not in last), *last):
        if n not in fs:  # a field the stage no longer has
            continue
        f, value = fs[n], getattr(cfg, n)
        default = f.default if f.default is not MISSING else f.default_factory()
        if value == default and n not in always:
            continue
        flag = "--" + n.replace("_", "-")
        if isinstance(value, bool):
            if not value:  # a store_true switch turns nothing off
                raise ValueError(f"{script} {flag}: a switch whose default is on has no command-line spelling")
            argv.append(flag)
        else:
            argv += [flag, f"{value:g}" if isinstance(value, float) else str(value)]
    return argv


HEAD_ARGV_ORDER = ("task", "history", "past_tokens", "regression", "seed", "steps", "lr", "batch_size", "no_cache",
                   "past_actions", "no_obs_mask", "zero_unsupervised", "hide_past_proprio", "width", "layers",
                   "episodes", "nuisance", "dropout")  # the order the plan's head commands have always had (the
#                          report lists them); a field not named here (a new flag) follows in head.Config's order


def head_args(cfg: head.Config) -> list:
    """The head.py command of cfg: --task, --history and --runs always, every other field that differs from
    head.Config's default (a new head.py flag included, with no change here), --name and --runs last."""
    return config_argv("head.py", cfg, HEAD_ARGV_ORDER, ("name", "runs"), always=("task", "history", "runs"))


def head_resolved(cfg: head.Config) -> head.Config:
    """cfg as head.py resolves it before training (past_tokens -1: all To-1; future -1: the paper's table), the
    config its checkpoint records."""
    c = cfg.history - 1 if cfg.past_tokens < 0 else cfg.past_tokens
    return replace(cfg, past_tokens=c, future=data.FUTURE_TOKENS[cfg.history] if cfg.future < 0 else cfg.future)


def head_name(cfg: head.Config) -> str:
    """The name head.py gives cfg's checkpoint: --name, else its variant's (h16_ptp_s0)."""
    return cfg.name or head.variant_name(head_resolved(cfg))


def eval_args(cfg: infer.Config) -> list:
    """The infer.py command of cfg: --task, --head (when given), --samples and --episodes, --gifs, --runs always (these last),
    --denoise-steps whenever DDIM samples, every other field that differs from infer.Config's default."""
    always = ("task", *("head",) * bool(cfg.head), "samples", "episodes", "gifs", "runs") + (
        ("denoise_steps",) * (cfg.method == "ddim"))  # no --head: infer.py's default head
    return config_argv("infer.py", cfg, ("task", "head", "samples", "select", "chunk", "method", "denoise_steps",
                                         "eta", "corrupt_history"), ("episodes", "gifs", "runs"), always)


class Plan:
    """The ordered jobs of the chosen experiments; shared jobs (the PTP h16 head) appear once."""

    def __init__(self, cfg: Config):
        self.cfg, self.jobs, self.evals, self.eval_key = cfg, {}, [], {}

    def add(self, job: Job):
        self.jobs.setdefault(job.key, job)
        return job.key

    def demos(self, task, exp, runs):
        """A data.py job where the folder's demos are not the defaults (OWN_DEMOS) -> [its key], else [] (the
        encoder collects default demos itself when they are missing)."""
        own = OWN_DEMOS.get(os.path.basename(os.path.normpath(runs)))
        if not own:
            return []
        dcfg = data.DataConfig(task=task, runs=runs, **own)

        def check():
            path = data.demos_path(runs, task)
            return os.path.exists(path) and all(data.demo_settings(path).get(k, 1) == v for k, v in own.items())
        argv = config_argv("data.py", dcfg, ("task", *own), ("runs",), always=("task", "runs"))
        return [self.add(Job(f"{runs}/{task} demos", argv, exp, [], check, config=dcfg, want=dcfg))]

    def encoder(self, task, exp, runs=None):
        runs = runs or self.cfg.runs
        path = os.path.join(runs, task, "encoder.pt")
        own = dict(OWN_ENCODERS.get(os.path.basename(os.path.normpath(runs)), {}))  # A.1's encoder, scale's, ...
        steps = max(1, round(self.cfg.encoder_steps * own.pop("step_fraction", 1.0)))
        ecfg = encoder.Config(task=task, runs=runs, steps=steps, **own)

        def check():
            ck, demos = load_checkpoint(path), data.demos_path(runs, task)
            return bool(ck) and os.path.exists(demos) and ck.get("demos_hash") == cli.file_hash(demos) \
                and same_config(ck["config"], ecfg)
        argv = config_argv("encoder.py", ecfg, ("task", *own), ("steps", "runs"), always=("task", "runs"))
        return self.add(Job(f"{runs}/{task} encoder", argv, exp, self.demos(task, exp, runs), check, path,
                            config=ecfg, want=ecfg, output=path))

    def cache(self, task, exp, runs=None):
        runs = runs or self.cfg.runs
        enc = self.encoder(task, exp, runs)
        return self.add(Job(f"{runs}/{task} cache", ["cache.py", "--task", task, "--runs", runs], exp, [enc],
                            lambda: os.path.exists(os.path.join(runs, task, "encoder.pt"))
                            and cache.check_cache(runs, task) is None))

    def head(self, task, exp, history, runs=None, **kw):
        """A head.py job (and its encoder and cache) -> (its key, its name); kw: head.Config fields, steps and
        batch_size by default --head-steps and --head-batch."""
        runs = runs or self.cfg.runs
        cfg = head.Config(task=task, history=history, runs=runs,
                          **{"steps": self.cfg.head_steps, "batch_size": self.cfg.head_batch, **kw})
        name, want = head_name(cfg), head_resolved(cfg)
        path = head_file(runs, task, name)
        deps = [self.encoder(task, exp, runs) if want.no_cache else self.cache(task, exp, runs)]

        def check():
            ck, enc = load_checkpoint(path), os.path.join(runs, task, "encoder.pt")
            if not ck or not os.path.exists(enc) or ck.get("encoder_hash") != cli.file_hash(enc):
                return False
            return same_config(ck["config"], want)
        cost = want.steps * want.batch_size * (want.history + want.future) * want.width ** 2 * want.layers
        cost *= UNCACHED_STEP_COST if want.no_cache else 1
        return self.add(Job(f"{runs}/{task} head {name}", head_args(cfg), exp, deps, check, path, cost, cfg, want,
                            path)), name

    def eval(self, task, exp, head_key_name, samples=1, select="ptp", chunk=8, corrupt="none", runs=None,
             sampler=DEFAULT_SAMPLER, action_noise=0.0, episodes=None):
        runs, episodes = runs or self.cfg.runs, episodes or self.cfg.episodes
        head_key, name = head_key_name
        method, steps, eta = (*sampler, 0.0)[:3]  # (method, steps[, DDIM's eta])
        sampler_name = infer.sampler_name(method, steps, eta)
        icfg = infer.Config(task=task, runs=runs, head=head_file(runs, task, name), samples=samples, select=select,
                            chunk=chunk, episodes=episodes, corrupt_history=corrupt, gifs=self.cfg.gifs,
                            method=method, denoise_steps=steps, eta=eta, action_noise=action_noise)
        stem = infer.output_stem(icfg, name)

        def check():
            res = read_json(stem + ".json")
            if not res or not os.path.exists(icfg.head) or res.get("head_hash") != cli.file_hash(icfg.head):
                return False
            return same_eval(res["config"], res.get("head_config", {}), icfg)
        key = self.add(Job(f"{runs}/{task} eval {os.path.basename(stem)}", eval_args(icfg), exp, [head_key], check,
                           config=icfg, want=icfg, output=stem + ".json"))
        self.evals.append(dict(task=task, exp=exp, name=name, samples=samples, select=select, chunk=chunk,
                               corrupt=corrupt, runs=runs, stem=stem, key=key, head_key=head_key,
                               sampler=sampler_name, action_noise=action_noise, episodes=episodes))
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
        self.add(Job(f"{self.cfg.runs}/{task} predictability", argv, exp, deps, check, want=predictability.Config(),
                     output=out))


def predictability_current(res, runs, task, files) -> bool:
    """Did predictability.py write res (its JSON) from exactly these rollout files as they are now, and from the
    task's demos as they are now? Stored rollouts are matched by file name: their paths are spelled as on the
    command line that ran."""
    got = {os.path.basename(f): r for f, r in res.get("rollouts", {}).items()}
    if set(got) != {os.path.basename(f) for f in files}:
        return False
    return all(os.path.exists(f) and got[os.path.basename(f)]["hash"] == cli.file_hash(f) for f in files) \
        and res["expert"]["hash"] == cli.file_hash(data.demos_path(runs, task))


def main_row_name(task, kw):
    """A main-table row's name, as --rows spells it: its head's name without the seed (h16_noptp_zeroin)."""
    return head_name(head.Config(task=task, **kw)).rsplit("_s0", 1)[0]


def plan_name(plan, task, kw, seed):
    """The head name the plan gave a row (head.Config fields, history included) at this seed."""
    return head_name(head.Config(task=task, steps=plan.cfg.head_steps, seed=seed, **kw))


def build_plan(cfg: Config, experiments, tasks) -> Plan:
    """Every job of the chosen experiments on the chosen tasks (each on those of its PLAN_TASKS), in the order
    they should run: experiment by experiment in modules()' order (main first: it feeds the rest), task by task."""
    p = Plan(cfg)
    for exp in modules():
        if exp.NAME in experiments:
            for task in tasks:
                if task in exp.PLAN_TASKS:
                    exp.plan(p, task)
    return p


def row_names() -> list:
    """Every name --rows accepts: each experiment's row_names() (main's and scale's), in modules()' order."""
    return list(dict.fromkeys(r for exp in modules() for r in getattr(exp, "row_names", list)()))


def records_dir(cfg) -> str:
    """--records, else the committed docs/records/ for the default runs/, else <runs>/records/ beside another
    run's artefacts (a run at another recipe, a test's tiny run: never mixed into the committed records)."""
    if cfg.records:
        return cfg.records
    return records.RECORDS if cfg.runs == "runs" else os.path.join(cfg.runs, "records")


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
