"""The results as data: one small JSON record per finished job, committed under docs/records/.

runs/ holds weights, caches, rollouts and GIFs, and git ignores it. What a number of docs/results.md
rests on is copied out of it into a record: the command, the commit and the CPU it ran on, the hashes of
its inputs, its seconds and its outcome (an evaluation's per-episode results, a head's training time and
loss, a measurement's figures). A record is kilobytes; it holds no weights and no frames.

    runs/lh_aloha/encoder.pt                 ->  docs/records/lh_aloha/encoder.json
    runs/lh_aloha/head_h16_ptp_s0.pt         ->  docs/records/lh_aloha/head_h16_ptp_s0.json
    runs/lh_aloha/eval_h16_ptp_s0_1.json     ->  docs/records/lh_aloha/eval_h16_ptp_s0_1.json
    runs/lh_aloha/predictability.json        ->  docs/records/lh_aloha/predictability.json
    runs/lh_aloha/mechanism.json             ->  docs/records/lh_aloha/mechanism_<head>.json (one per head)
    runs/ablation_encoder_noptp/lh_aloha/... ->  docs/records/ablation_encoder_noptp/lh_aloha/...
    runs/bench.json                          ->  docs/records/bench.json

The report (repro/report.py) reads records only, so a fresh clone regenerates docs/results.md. A record
counts for a cell when its configuration is today's recipe for that job, and its inputs' hashes are the
files that its upstream records describe (an eval of THIS head, trained on THIS encoder).

    python -m repro.records                  # record every finished artefact under runs/ (experiments.py does it
                                             # after each job; run it after a command run by hand)
    python -m repro.records --runs /tmp/exp/runs --commit d026c16   # artefacts made elsewhere, at a known commit
"""
from __future__ import annotations

import glob
import json
import os
import platform
import subprocess
import sys
import time
from dataclasses import dataclass, field, fields

import cli

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))  # the repository
RECORDS = os.path.join(ROOT, "docs", "records")


# ------------------------------------------------------------------------------------------ THE MACHINE
def cpu_model() -> str:
    """The CPU's model name (/proc/cpuinfo), else platform's: every timing travels with it."""
    try:
        for line in open("/proc/cpuinfo"):
            if line.lower().startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def commit() -> str:
    """The commit the code runs at, with '+dirty' when tracked files differ from it ('unknown' outside git)."""
    try:
        sha = subprocess.run(["git", "rev-parse", "--short=12", "HEAD"], cwd=ROOT, capture_output=True, text=True,
                             check=True).stdout.strip()
        dirty = subprocess.run(["git", "diff", "--quiet", "HEAD", "--", "*.py"], cwd=ROOT).returncode != 0
        return sha + ("+dirty" if dirty else "")
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


# ------------------------------------------------------------------------------------- PATHS
def record_relpath(runs: str, artefact: str) -> str:
    """runs/lh_aloha/head_h16_ptp_s0.pt -> lh_aloha/head_h16_ptp_s0.json: the artefact's place under runs/."""
    rel = os.path.relpath(artefact, runs)
    if rel.startswith(".."):
        raise ValueError(f"{artefact} lies outside {runs}")
    return os.path.splitext(rel)[0] + ".json"


def mechanism_relpath(task_rel: str, head_name: str) -> str:
    return os.path.join(task_rel, f"mechanism_{head_name}.json")


# --------------------------------------------------------------------------------- FROM AN ARTEFACT
def _load_torch(path):
    import torch
    return torch.load(path, map_location="cpu", weights_only=False)


def _final_loss(curve):
    return float(curve[-1][1]) if curve else None


def weights_hash(ck) -> str:
    """A hash of every tensor of a checkpoint, by key, and of nothing else. The file hash also covers the
    training's own seconds (train_seconds, the curve's times), so a bit-identical rebuild has a new file hash
    and the same weights hash."""
    import hashlib
    import torch
    h = hashlib.sha256()

    def walk(prefix, obj):
        if isinstance(obj, dict):
            for k in sorted(obj, key=str):
                walk(f"{prefix}/{k}", obj[k])
        elif isinstance(obj, torch.Tensor):
            h.update(f"{prefix}:{obj.dtype}:{tuple(obj.shape)}".encode())
            h.update(obj.detach().cpu().contiguous().reshape(-1).view(torch.uint8).numpy().tobytes() if obj.numel() else b"")
    walk("", ck)
    return h.hexdigest()[:16]


def from_encoder(path) -> dict:
    ck = _load_torch(path)
    return {"kind": "encoder", "config": ck["config"], "inputs": {"demos_hash": ck.get("demos_hash")},
            "outcome": {"file_hash": cli.file_hash(path), "weights_hash": weights_hash(ck),
                        "train_seconds": ck.get("train_seconds"),
                        "torch_threads": ck.get("torch_threads"), "final_loss": _final_loss(ck.get("curve"))}}


def from_head(path) -> dict:
    ck = _load_torch(path)
    n_params = sum(v.numel() for v in ck["model"].values())
    return {"kind": "head", "config": ck["config"], "model_config": ck["model_config"],
            "inputs": {k: ck.get(k) for k in ("encoder_hash", "cache_hash", "demos_hash")},
            "outcome": {"file_hash": cli.file_hash(path), "weights_hash": weights_hash(ck),
                        "train_seconds": ck.get("train_seconds"),
                        "final_loss": _final_loss(ck.get("curve")), "params": n_params,
                        "curve": [[int(c[0]), round(float(c[1]), 5)] for c in ck.get("curve", [])]}}  # (step, loss)


def from_eval(path) -> dict:
    """An evaluation's JSON, kept whole (config, hashes, per-episode seeds, successes, steps and outcomes), with
    the names of the GIFs it wrote beside it (they stay under runs/)."""
    res = json.load(open(path))
    stem = os.path.splitext(path)[0]
    gifs = sorted(os.path.basename(g) for g in glob.glob(glob.escape(stem) + "_ep*_*.gif"))
    return {"kind": "eval", "config": res["config"], "inputs": {"head_hash": res["head_hash"],
                                                                "encoder_hash": res.get("encoder_hash")},
            "outcome": {**res, "gifs": gifs}}


def from_predictability(path) -> dict:
    res = json.load(open(path))
    hashes = {os.path.basename(f): r["hash"] for f, r in res.get("rollouts", {}).items()}
    return {"kind": "predictability", "config": res.get("config", {}),
            "inputs": {"rollouts": hashes, "demos_hash": res.get("expert", {}).get("hash")}, "outcome": res}


def from_mechanism(path) -> dict:
    """-> {head name: record}: mechanism.json holds one entry per head of its task."""
    res = json.load(open(path))
    return {name: {"kind": "mechanism", "config": res["config"], "inputs": {"head_hash": r.get("head_hash")},
                   "outcome": r} for name, r in res.get("results", {}).items()}


def from_bench(path) -> dict:
    res = json.load(open(path))
    return {"kind": "bench", "config": res.get("config", {}), "inputs": {}, "outcome": res}


# ------------------------------------------------------------------------------------------ WRITING
def meta(command: str, seconds=None, commit_id=None, threads=None, finished=None, kernels=None) -> dict:
    """What every record says of how it was made. The commit is the run's: experiments.py passes its own; an
    artefact converted afterwards names it with --commit, else 'unknown' (the checkout may be a later one).
    kernels: torch's CPU kernels the job ran (cpu_kernels), when its runner logged them."""
    return {"command": command, "commit": commit_id or "unknown", "cpu": cpu_model(),
            "cores": os.cpu_count(), "threads": threads, "seconds": seconds, "cpu_kernels": kernels,
            "finished": finished or time.strftime("%Y-%m-%d %H:%M:%S")}


def cpu_kernels() -> str:
    """The SIMD kernels torch runs here (AVX2, AVX512). PITFALL: float sums differ between them, so a training
    rebuilds its weights bit for bit only on the same kernels: on an AVX-512 CPU, ATEN_CPU_CAPABILITY=avx2 and
    ONEDNN_MAX_CPU_ISA=AVX2 give an AVX2 CPU's (README, Seeds)."""
    import torch
    return torch.backends.cpu.get_cpu_capability()


def write(records: str, relpath: str, record: dict) -> str:
    """One record, atomically, keys sorted: the same record is the same bytes (a rerun changes no diff)."""
    path = os.path.join(records, relpath)
    os.makedirs(os.path.dirname(path), exist_ok=True)
    cli.atomic_write_bytes(path, (json.dumps(record, indent=1, sort_keys=True) + "\n").encode())
    return path


def add_invocation(records: str, run: dict) -> str:
    """Append one run of experiments.py (its flags, elapsed time, jobs, CPU) to invocations.json."""
    path = os.path.join(records, "invocations.json")
    runs = (read_json(path) or {}).get("runs", [])
    return write(records, "invocations.json", {"kind": "invocations", "runs": runs + [run]})


def load_all(records: str = RECORDS) -> dict:
    """{relpath: record} of every record under the folder (an unreadable one is skipped, and named)."""
    out = {}
    for path in sorted(glob.glob(os.path.join(records, "**", "*.json"), recursive=True)):
        try:
            out[os.path.relpath(path, records)] = json.load(open(path))
        except (OSError, ValueError):
            print(f"records: skipped unreadable {path}", file=sys.stderr)
    return out


# ------------------------------------------------------------------------------ A RECORD AGAINST A JOB
def _same(a, b):  # floats by isclose: an lr from arithmetic (3 * 1e-3) is not == 0.003 from the command line
    import math
    return math.isclose(a, b, rel_tol=1e-9) if isinstance(a, float) and isinstance(b, float) else a == b


BOOKKEEPING = {"task", "runs", "device", "log_every", "name", "save_every", "resume",  # change nothing trained,
               "head", "gifs", "gif_size"}                                               # nor evaluated


def same_config(got: dict, want) -> bool:
    """A recorded config (a record's, a checkpoint's) against the wanted one (a dataclass), on every field that
    changes the outcome: a new default --lr or --batch-size makes it stale (retrains), a new --log-every does
    not. A field it lacks (it predates the flag) counts as that flag's default, so adding a flag keeps it."""
    from dataclasses import fields
    return all(_same(got.get(f.name, f.default), getattr(want, f.name)) for f in fields(want)
               if f.name not in BOOKKEEPING)


def same_eval(got: dict, head_config: dict, want) -> bool:
    """An evaluation's recorded config (infer.py's, with its head's) against the wanted infer.Config, on the flags
    that change its outcome. The sampler counts only for a diffusion head, and DDPM ignores --denoise-steps; a
    flag the evaluation predates counts as its default."""
    import infer
    flag = lambda k: got.get(k, getattr(type(want), k))
    keys = ("samples", "select", "chunk", "episodes", "corrupt_history", "past_given", "seed")
    same = all(_same(flag(k), getattr(want, k)) for k in keys)
    sampler = infer.sampler_name(flag("method"), flag("denoise_steps"), flag("eta"))
    return same and (head_config.get("regression") or
                     sampler == infer.sampler_name(want.method, want.denoise_steps, want.eta))


def matches(job, record) -> bool:
    """Is this record today's recipe for this job? (Its inputs' hashes are checked by the caller, against the
    records of the job's inputs.)"""
    if record.get("kind") != job.kind:
        return False
    if job.kind == "eval":
        return same_eval(record["config"], record["outcome"].get("head_config", {}), job.want)
    if job.kind == "predictability":
        return record["outcome"].get("folds") == job.want.folds
    return same_config(record["config"], job.want)


def _hashes(inputs) -> set:
    """Every hash a record names as an input (nested: predictability names one per rollout file)."""
    out = set()
    for v in inputs.values():
        out |= _hashes(v) if isinstance(v, dict) else {v}
    return out


class Store:
    """The records of a plan's jobs. A job's record counts (`get`) when it exists, is today's recipe for the job
    (`matches`), and names as inputs the files its upstream jobs' counting records describe: an evaluation of
    exactly that head, trained on exactly that encoder. A job without a record of its own (the cache:
    deterministic from the encoder) passes its inputs' records through."""

    def __init__(self, plan, records: str = RECORDS):
        self.plan, self.root, self.all, self._memo = plan, records, load_all(records), {}
        self.stale = {}  # relpath -> why: records that exist but do not count (the report names them)

    def relpath(self, key):
        job = self.plan.jobs[key]
        return record_relpath(self.plan.cfg.runs, job.output) if job.output else None

    def upstream(self, key) -> list:
        """The counting records of the job's inputs (through record-less jobs), or None if one is missing."""
        out = []
        for d in self.plan.jobs[key].deps:
            got = [self.get(d)] if self.relpath(d) else self.upstream(d)
            if got is None or None in got:
                return None
            out += got
        return out

    def get(self, key):
        """The job's record if it counts, else None."""
        if key not in self._memo:
            self._memo[key] = self._check(key)
        return self._memo[key]

    def _check(self, key):
        rel = self.relpath(key)
        rec = self.all.get(rel) if rel else None
        if rec is None:
            return None
        if not matches(self.plan.jobs[key], rec):
            self.stale[rel] = "its configuration is not today's recipe"
            return None
        up = self.upstream(key)
        if up is None:
            self.stale[rel] = "an input has no current record"
            return None
        named = _hashes(rec["inputs"])
        if not all(named & stands_for(u) for u in up):
            self.stale[rel] = "it ran on other inputs than the current records describe"
            return None
        return rec

    def extra(self, relpath, head_key=None):
        """A record outside the plan (mechanism, bench, an evaluation made by hand), if it exists and, when
        head_key is given, names that head's current record as its input."""
        rec = self.all.get(relpath)
        if rec is None or head_key is None:
            return rec
        head = self.get(head_key)
        if head is None or rec["inputs"].get("head_hash") not in stands_for(head):
            self.stale[relpath] = "it measured another head than the current record describes"
            return None
        return rec


def stands_for(rec) -> set:
    """The hashes by which a downstream record names this one's artefact: a checkpoint's file (or its rebuilds',
    with_rebuild), an evaluation's rollouts."""
    if rec.get("kind") == "eval":
        return {rec["outcome"]["rollouts_hash"]}
    return {rec["outcome"]["file_hash"]} | {r["file_hash"] for r in rec.get("rebuilds", [])}


# ------------------------------------------------------------------------------------------ CONVERTING
BUILD = {"encoder": from_encoder, "head": from_head, "eval": from_eval, "predictability": from_predictability}


def record_job(plan, key, records=RECORDS, ledger_entry=None, commit_id=None) -> str | None:
    """Write the record of a finished job of the plan from its artefact -> the record's path (None: the job makes
    no record, the cache). ledger_entry: what experiments.py logged of the run (seconds, threads, finish time)."""
    job = plan.jobs[key]
    if job.kind not in BUILD or not job.output:
        return None
    rec = BUILD[job.kind](job.output)
    entry = ledger_entry or {}
    seconds = entry.get("seconds", rec["outcome"].get("train_seconds", rec["outcome"].get("seconds")))  # eval: its own
    rec["meta"] = meta(job.command, seconds, entry.get("commit") or commit_id or "unknown", entry.get("threads"),
                       entry.get("finished"), entry.get("cpu_kernels"))
    relpath = record_relpath(plan.cfg.runs, job.output)
    return write(records, relpath, with_rebuild(job, read_json(os.path.join(records, relpath)), rec, records))


DERIVED = ("cache_hash",)  # inputs with no record of their own: the cache file names its encoder's file hash, so a
                          # rebuilt encoder's cache differs in bytes, not in embeddings (the encoder is compared)


def same_weights(job, old, new, canon) -> str | None:
    """How a new checkpoint's record shows that it holds the old record's weights, or None when it may not.
    Both must be today's recipe for the job on the same inputs (a rebuilt input counting as its original,
    canon), with equal weights hashes or, for a record written before weights were hashed, the same final loss
    to the last digit (and, for a head, the same loss curve): a training that differed in any update would not
    reproduce it."""
    if old is None or old.get("kind") not in ("encoder", "head") or not matches(job, old):
        return None
    named = lambda inputs: {k: canon.get(v, v) for k, v in inputs.items() if k not in DERIVED}  # noqa: E731
    if named(old["inputs"]) != named(new["inputs"]):
        return None
    o, n = old["outcome"], new["outcome"]
    known = o.get("weights_hash") or next((r["weights_hash"] for r in old.get("rebuilds", [])), None)
    if known:
        return "weights hash" if known == n["weights_hash"] else None
    same = o.get("final_loss") is not None and o["final_loss"] == n["final_loss"] and o.get("curve") == n.get("curve")
    return "final loss and loss curve" if same else None


def with_rebuild(job, old, new, records) -> dict:
    """The record to write for a new checkpoint: the old record, naming the new file as a rebuild of it, when the
    two hold the same weights (same_weights); else the new record. So rebuilding an encoder in a fresh clone
    (runs/ is not committed) keeps current every downstream record that names the old file."""
    if old is None or old.get("kind") not in ("encoder", "head"):  # no checkpoint on record: nothing to read
        return new
    canon = {r["file_hash"]: rec["outcome"]["file_hash"] for rec in load_all(records).values()
             for r in rec.get("rebuilds", [])}
    how = same_weights(job, old, new, canon)
    if how is None or new["outcome"]["file_hash"] in stands_for(old):
        return old if how else new
    rebuilt = {"file_hash": new["outcome"]["file_hash"], "weights_hash": new["outcome"]["weights_hash"],
               "same_by": how, "train_seconds": new["outcome"]["train_seconds"], "meta": new["meta"]}
    return {**old, "rebuilds": old.get("rebuilds", []) + [rebuilt]}


def convert(plan, records=RECORDS, commit_id=None) -> list:
    """Record every job of the plan whose artefact under runs/ is current, every evaluation made by hand, and every
    mechanism and bench result there -> the records written. A record that already describes its artefact as it
    is stays as written (it names the run that made it, not this conversion)."""
    runs = plan.cfg.runs
    ledger = (read_json(os.path.join(runs, "experiments.json")) or {}).get("jobs", {})
    old = load_all(records)
    written = []
    for key, job in plan.jobs.items():
        if job.kind in BUILD and job.output and os.path.exists(job.output) and job.check():
            if not _unchanged(old.get(record_relpath(runs, job.output)), job.output):
                written.append(record_job(plan, key, records, ledger.get(key), commit_id))
    planned = {os.path.abspath(j.output) for j in plan.jobs.values() if j.kind == "eval"}
    for path in sorted(glob.glob(os.path.join(runs, "**", "eval_*.json"), recursive=True)):
        by_hand = os.path.abspath(path) not in planned  # an evaluation run by hand (--past-given, say)
        if by_hand and not _unchanged(old.get(record_relpath(runs, path)), path):
            written.append(record_by_hand(runs, path, records, commit_id))
    for path in sorted(glob.glob(os.path.join(runs, "**", "mechanism.json"), recursive=True)):
        task_rel = os.path.relpath(os.path.dirname(path), runs)
        res = read_json(path)
        for name, rec in from_mechanism(path).items():
            if old.get(mechanism_relpath(task_rel, name), {}).get("outcome") == rec["outcome"]:
                continue  # measured before: its record stays as written
            rec["meta"] = meta(mechanism_command(res["config"], name), commit_id=commit_id)
            written.append(write(records, mechanism_relpath(task_rel, name), rec))
    ledger_runs = (read_json(os.path.join(runs, "experiments.json")) or {}).get("invocations", [])
    recorded = (read_json(os.path.join(records, "invocations.json")) or {}).get("runs", [])
    for run in ledger_runs:  # the runs of experiments.py that made these artefacts, each once
        if not any(r["finished"] == run["finished"] and r["argv"] == run["argv"] for r in recorded):
            written.append(add_invocation(records, {**run, "commit": run.get("commit") or commit_id or "unknown"}))
            recorded = read_json(os.path.join(records, "invocations.json"))["runs"]
    bench = os.path.join(runs, "bench.json")
    if os.path.exists(bench):
        rec = from_bench(bench)
        if old.get("bench.json", {}).get("outcome") != rec["outcome"]:  # measured before: its record stays as written
            out = rec["outcome"]  # the command as the bench wrote it (before it did: the bare command)
            rec["meta"] = meta(out.get("command", "python -m repro.bench"), out.get("seconds"), commit_id,
                               finished=out.get("finished"))
            written.append(write(records, "bench.json", rec))
    return written


def mechanism_command(config, head_name) -> str:
    """python -m repro.mechanism for one head, with the flags of the run that measured it."""
    from repro import mechanism
    from repro.jobs import config_argv
    known = {f.name for f in fields(mechanism.Config)}
    cfg = mechanism.Config(**{**{k: v for k, v in config.items() if k in known}, "heads": head_name})
    return "python " + " ".join(config_argv("-m repro.mechanism", cfg, ("task", "heads"), ("runs",),
                                            ("task", "heads", "runs")))


def _unchanged(rec, artefact) -> bool:
    """Does this existing record already describe the artefact as it is? Then it is kept as written (its commit,
    CPU and time are the run's, not the converting machine's)."""
    if rec is None:
        return False
    if artefact.endswith(".pt"):
        return cli.file_hash(artefact) in stands_for(rec)
    now = read_json(artefact) or {}
    return rec["outcome"].get("rollouts_hash", rec["outcome"]) == now.get("rollouts_hash", now)


def record_by_hand(runs, path, records, commit_id=None) -> str:
    """The record of an infer.py evaluation outside the plan, with the command its config spells (infer.Config's
    fields that differ from their defaults). It counts where the report asks for it by name and its head's
    current record is the head it names (Store.extra)."""
    import infer
    from repro.jobs import eval_args
    rec = from_eval(path)
    known = {k: v for k, v in rec["config"].items() if k in {f.name for f in fields(infer.Config)}}
    rec["meta"] = meta("python " + " ".join(eval_args(infer.Config(**known))), rec["outcome"].get("seconds"), commit_id,
                       finished=time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(os.path.getmtime(path))))
    return write(records, record_relpath(runs, path), rec)


def read_json(path):
    """The JSON at path, or None when it is missing or unreadable (a job not run yet, or killed mid-write)."""
    try:
        with open(path) as fh:
            return json.load(fh)
    except (OSError, ValueError):
        return None


@dataclass
class Config:
    runs: str = field(default="runs", metadata={"help": "root folder of the artefacts to record"})
    records: str = field(default="", metadata={"help": "folder of the records (default: the committed "
                                                       "docs/records/ for --runs runs, else <runs>/records/)"})
    commit: str = field(default="", metadata={"help": "the commit the artefacts were made at, for those whose run "
                                                      "did not log it (default: 'unknown')"})


def main(cfg: Config):
    from repro import report
    from repro.jobs import Config as PlanConfig, canonical_runs
    if not os.path.isdir(cfg.runs):
        raise cli.UserError(f"--runs {cfg.runs}: no such folder; run `python -m repro.experiments` first")
    from repro.jobs import records_dir
    plan = report.full_plan(PlanConfig(runs=canonical_runs(cfg.runs), records=cfg.records))
    folder = records_dir(plan.cfg)
    written = convert(plan, folder, cfg.commit or None)
    print(f"{len(written)} records under {folder}")


if __name__ == "__main__":
    sys.argv[0] = "python -m repro.records"
    cli.run_main(main, cli.parse_config(Config, description=__doc__.split("\n")[0]))
