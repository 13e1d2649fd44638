"""Reproduce the paper's experiments at CPU scale: one command trains what is missing, evaluates, and reports.

Every experiment is a module, repro/exp_<name>.py, that adds its jobs to the plan (jobs.py), and every job
is one command of a top-level stage (encoder.py, cache.py, head.py, infer.py, predictability.py): the
report can show the exact command behind each number, and you can rerun any of them by hand. A job is
skipped when its artefact already exists and is linked to its inputs by hash, so a killed run resumes
where it stopped and a rerun only rewrites the report. A training job killed mid-run continues from its resumable state (`--resume`).

    experiment      what it trains / evaluates (per task)                           paper
    main            diffusion & regression x {PTP, no-PTP, no-history}, B=1, chunk 8  Table 1
    history         PTP heads at history 2, 4, 8, 16                                  Fig. 6
    diagnostic      h16 heads (PTP, no-PTP) with the history shuffled / truncated,    (ours)
                    and both trained with the past proprio hidden
    verify          B = 1, 3, 5, 10, PTP pick vs random pick: closed loop (chunk 1,   Fig. 7
                    DDIM-10 for its cost) for the PTP head with and without the
                    observation mask, and an under-trained (1,000-step) head at chunk 8
    predictability  eps_expert / eps_policy, K = 1 and 15, for c = none/half/full     Fig. 2, 5
    caching         success vs training minutes, cached vs uncached (--no-cache)      Fig. 8
    ablations       encoder- vs decoder-PTP (A.1), chunk 1 vs 8 (A.2), past actions   App. A
                    as inputs with and without PTP (A.3)
    budget          the diffusion rows of the main table again at lr 1e-3 x 6000 and   (ours)
                    x 12000 steps, on the two long-horizon tasks
    scale           h16 PTP and no-PTP with a larger decoder (width 128, 4 layers) on  (ours)
                    the paper's demo count (50 for lh_aloha), the default decoder on
                    50 demos, with 64 nuisance features per frame, and with the
                    paper's dropout 0.3; two tasks

Run from the repository root:

    python -m repro.experiments --only main                   # the main table, one training seed, 3 tasks
    python -m repro.experiments --only main --head-batch 64 --runs runs_b64   # the same at batch 64
    python -m repro.experiments --only main --task lh_square  # one task
    python -m repro.experiments --only main --seeds 3 --family diffusion   # + seeds 1, 2 of the diffusion rows
    python -m repro.experiments --only main --seeds 3 --rows h16_ptp,h16_noptp   # + seeds 1, 2 of two rows
    python -m repro.experiments --only diagnostic --seeds 3   # + seeds 1, 2 of the hidden-proprio pair
    python -m repro.experiments --only ablations --seeds 3 --task lh_square   # + seeds 1, 2 of the past-action pair
    python -m repro.experiments --only verify --seeds 3 --task lh_aloha   # + seeds 1, 2 of the closed-loop pair
    python -m repro.experiments --only scale --task lh_aloha  # the larger decoder on 50 demos, ...
    python -m repro.experiments --only scale --task lh_square --seeds 3 --rows h16_ptp_nz64,h16_noptp_nz64
    python -m repro.experiments                               # everything (see README for the times)
    python -m repro.experiments --report                      # only rewrite docs/results.md and its figures
    python -m repro.experiments --dry-run                     # list the jobs still to run, run nothing
    python -m repro.experiments --ray auto                    # each job a task of this machine's Ray cluster

Writes  docs/records/<the artefact's path under runs/>.json (a job's record as it finishes: the command, commit,
        CPU, seconds, inputs' hashes and outcome; --runs other than runs: <runs>/records/, or --records),
        docs/results.md and docs/fig_*.png from the records (--docs: another folder), runs/experiments.json
        (every job: command, seconds, exit code), runs/logs/<job>.log (each job's own output)
Jobs run --jobs at a time, each with cores/jobs threads: on a small CPU two 1-thread jobs side by side
train more steps per second in total than one 2-thread job.
With --ray, each job is a task of --threads CPUs on a Ray cluster instead (repro/ray_runner.py), as many at
once as its CPUs hold: the same command, log and record, on a filesystem every node shares.
"""
from __future__ import annotations

import importlib
import json
import os
import signal
import subprocess
import sys
import time
from dataclasses import dataclass, field, replace

import cli
import train
from repro import jobs, records, report
from repro.jobs import (TASKS, VARIANT_TASKS, Config, Job, Plan, build_plan, canonical_runs,
                        check_plan_flags, parse_list, read_json, row_names)

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))  # the repository: where the stage scripts are


@dataclass
class RunConfig(Config):
    __doc__ = Config.__doc__  # --help's description
    ray: str = field(default="", metadata={"help": "run every job as a task of the Ray cluster at this address "
                                                   "('auto', host:port, ray://host:port; 'local' starts one on "
                                                   "this machine), asking --threads CPUs (0: 1) a task; the "
                                                   "cluster's CPUs, not --jobs, set how many run at once. Every "
                                                   "node must see this checkout, the working directory and "
                                                   "--runs at the same paths (a shared filesystem); empty: "
                                                   "run the jobs on this machine"})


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
        cmdline = open(f"/proc/{pid}/cmdline", "rb").read()
    except OSError:
        return True  # no /proc: trust the pid
    return b"repro.experiments" in cmdline or b"experiments.py" in cmdline  # python -m repro.experiments, or the file


def _age(path):
    """Seconds since path was last written (0 when it vanished meanwhile)."""
    try:
        return time.time() - os.path.getmtime(path)
    except FileNotFoundError:
        return 0.0


class run_lock:
    """One experiments.py runs jobs in a runs/ folder at a time. Two would both find the same heads missing and
    train each twice, overwriting one another's resumable state. The lock file is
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


STOP_SECONDS = 120  # how long a stopped job may take to save its state before it is killed


class LocalPool:
    """Where the jobs run by default: child processes of this one, --jobs at a time, each with cores/jobs threads."""

    def __init__(self, cfg: Config):
        self.slots, self.threads = cfg.jobs, cfg.threads or max(1, (os.cpu_count() or 2) // cfg.jobs)

    def start(self, argv, log, env):
        """Run `python <argv>` with its output in log and env over this environment -> its handle."""
        fh = open(log, "w")
        # a process group of its own: a terminal's Ctrl-C reaches experiments.py alone, which passes ONE
        # SIGTERM on (stop); a second signal would make a training job quit without saving its last steps
        proc = subprocess.Popen([sys.executable, *argv], stdout=fh, stderr=subprocess.STDOUT,
                                env={**os.environ, **env}, process_group=0)
        return proc, fh, time.time()

    def poll(self, handle):
        """-> (exit code, seconds) once the job has ended, else None."""
        proc, fh, t0 = handle
        if proc.poll() is None:
            return None
        fh.close()
        return proc.returncode, time.time() - t0

    def stop(self, running) -> dict:
        """Pass a Ctrl-C / SIGTERM on to the running jobs and wait for them -> {key: exit code}: a training job
        finishes its step and saves its resumable state (train.deferred_interrupt). Without this, killing
        experiments.py would leave its jobs training on as orphans, beside whatever ran next."""
        for proc, *_ in running.values():
            if proc.poll() is None:
                proc.send_signal(signal.SIGTERM)
        for proc, fh, _ in running.values():
            try:
                proc.wait(timeout=STOP_SECONDS)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
            fh.close()
        return {k: proc.returncode for k, (proc, *_) in running.items()}

    def close(self):
        pass


def job_pool(cfg):
    """Where the jobs run: LocalPool, or with --ray the tasks of a Ray cluster (repro/ray_runner.py, imported only
    then). A pool has slots and threads, and starts, polls and stops jobs."""
    if not getattr(cfg, "ray", ""):  # a plain jobs.Config (the tests, report.py's plan) has no --ray
        return LocalPool(cfg)
    from repro import ray_runner
    return ray_runner.RayPool(cfg.ray, cfg.threads or 1, STOP_SECONDS)


def stop_jobs(pool, running):
    """Ctrl-C / SIGTERM: the pool stops its running jobs, each saving its progress, and each is named."""
    for k, code in pool.stop({k: handle for k, (handle, _) in running.items()}).items():
        ended = "not started" if code is None else f"exit {code}"
        print(f"[{time.strftime('%H:%M:%S')}] stopped {k} ({ended}; log {running[k][1]})", flush=True)


def _raise_interrupt(signum, frame):
    raise KeyboardInterrupt


def log_path(runs, key):
    """runs/logs/<job key, with / and spaces as _>.log: where a job's own output goes."""
    return os.path.join(runs, "logs", key.replace("/", "_").replace(" ", "_") + ".log")


def run_jobs(cfg: Config, plan: Plan, ledger_path: str) -> list:
    """Run the pending jobs in the pool (job_pool), as many at a time as it has slots, in plan order as their
    dependencies finish. -> failed keys. Ctrl-C or SIGTERM stops the running jobs too (each saves its progress)
    before experiments.py exits."""
    kept = lambda: records.Store(plan, jobs.records_dir(cfg))  # noqa: E731 (re-read: a finished job adds records)
    pending, on_record = to_run(plan, kept())
    print(f"{len(plan.jobs)} jobs planned, {len(plan.jobs) - len(pending) - on_record} already done, "
          + (f"{on_record} done on record (their artefacts are not under {cfg.runs}/), " if on_record else "")
          + f"{len(pending)} to run")
    below = {k: dependents(plan, k) for k in plan.jobs}  # every job downstream of k
    downstream = set().union(*(below[k] for k in pending)) - set(pending)
    if downstream:
        print(f"  {len(downstream)} of the done jobs take an input that is redone: each is checked again after it")
    if cfg.dry_run:
        for k in pending:
            print(f"  [{plan.jobs[k].experiment}] {plan.jobs[k].command}")
        return []
    pool = job_pool(cfg)  # before the SIGTERM handler below: ray.init installs one of its own
    env = {"OMP_NUM_THREADS": str(pool.threads), "LP_NUM_THREADS": str(pool.threads),
           "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    running, failed, done_keys, t_start = {}, [], set(plan.jobs) - set(pending), time.time()
    commit_id = records.commit()  # the code every job of this run runs (a later edit is the next run's)
    kernels = records.cpu_kernels()  # the jobs inherit this environment, ATEN_CPU_CAPABILITY included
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
            while ready and len(running) < pool.slots:
                k = ready.pop(0)
                pending.remove(k)
                job = plan.jobs[k]
                if job.check():  # made since the run started (by hand, say): running it again would redo it
                    done_keys.add(k)
                    pending = requeue(plan, pending, redo_after(plan, k, done_keys, kept()))
                    print(f"[{time.strftime('%H:%M:%S')}] done meanwhile, skipped: {job.command}", flush=True)
                    continue
                log, argv = log_path(cfg.runs, k), job_argv(job)
                running[k] = (pool.start([os.path.join(ROOT, argv[0]), *argv[1:]], log, env), log)
                how = "resume" if argv != job.argv else "start "
                print(f"[{time.strftime('%H:%M:%S')}] {how} {job.command}  (log {log})", flush=True)
            time.sleep(0.5)
            for k, (handle, log) in list(running.items()):
                ended = pool.poll(handle)
                if ended is None:
                    continue
                del running[k]
                (returncode, seconds), job = ended, plan.jobs[k]
                ok = returncode == 0 and job.check()
                (done_keys.add if ok else failed.append)(k)
                n_done += 1
                entry = {"command": job.command, "experiment": job.experiment, "seconds": round(seconds, 1),
                         "returncode": returncode, "threads": pool.threads, "parallel_jobs": pool.slots,
                         "finished": time.strftime("%Y-%m-%d %H:%M:%S"), "commit": commit_id, "cpu_kernels": kernels}
                record(ledger_path, "jobs", {k: entry})
                if ok:  # the small record that keeps the job's outcome once runs/ is gone
                    records.record_job(plan, k, jobs.records_dir(cfg), entry, commit_id)
                    pending = requeue(plan, pending, redo_after(plan, k, done_keys, kept()))  # it may make one stale
                left = len(pending) + len(running)
                print(f"[{time.strftime('%H:%M:%S')}] {'done' if ok else 'FAILED'} {job.command} in {seconds:.0f} s "
                      f"({n_done} finished, {left} left, {(time.time() - t_start) / 60:.1f} min so far)"
                      + ("" if ok else f": see {log}"), flush=True)
    except KeyboardInterrupt:
        stop_jobs(pool, running)
        raise
    finally:
        signal.signal(signal.SIGTERM, old_term)
        pool.close()
    run = {"finished": time.strftime("%Y-%m-%d %H:%M:%S"), "wall_seconds": round(time.time() - t_start, 1),
           "experiments": sorted({plan.jobs[k].experiment for k in plan.jobs}), "jobs_run": n_done,
           "failed": failed, "parallel_jobs": pool.slots, "argv": sys.argv[1:], "commit": commit_id,
           "cpu": records.cpu_model()}
    record(ledger_path, "invocations", [run])
    if n_done:
        records.add_invocation(jobs.records_dir(cfg), run)
    return failed


def record(ledger_path, section, entries):
    """Add entries to runs/experiments.json, re-reading it first: another experiments.py may be writing too."""
    ledger = read_json(ledger_path) or {}
    if section == "jobs":
        ledger.setdefault("jobs", {}).update(entries)
    else:
        ledger.setdefault(section, []).extend(entries)
    cli.atomic_write_bytes(ledger_path, json.dumps(ledger, indent=1).encode())


def start_order(plan, ready, waiting):
    """Which ready job to start first. Jobs that train nothing (a cache, an evaluation: seconds) go before
    any training job, so a number appears as soon as its head is trained and a killed run keeps it; the
    training jobs then go by how many jobs wait for them (an encoder unblocks its task's every job), then
    the costliest first (an h16 head before an h2 one: a run that saves its short jobs for last ends with
    them side by side, not with one long job and an idle core), then in plan order. Without the first
    rule `--seeds 3` would train every head before the first evaluation."""
    return sorted(ready, key=lambda k: (bool(plan.jobs[k].artefact), -waiting[k], -plan.jobs[k].cost))  # stable


def requeue(plan, pending, redo):
    """pending with the jobs of redo back in the queue, in plan order."""
    queued = set(pending) | set(redo)
    return [j for j in plan.jobs if j in queued]


def to_run(plan, store) -> tuple:
    """-> (the keys to run in plan order, how many count as done on their records alone). A job runs when its
    artefact under runs/ is missing or stale and it has no current record (the store), or when a job that runs
    needs its artefact: a fresh clone, which has the records but no runs/, runs only what the records lack, and
    rebuilds an encoder only for a new head on it (the rebuild keeps the old record: records.with_rebuild)."""
    stale = {k for k, j in plan.jobs.items() if not j.check()}
    feeds = {d for j in plan.jobs.values() for d in j.deps}
    run = {k for k in stale if (store.get(k) is None if store.relpath(k) else k not in feeds)}  # a cache: if needed
    todo = list(run)
    while todo:
        for d in plan.jobs[todo.pop()].deps:
            if d in stale and d not in run:
                run.add(d)
                todo.append(d)
    return [k for k in plan.jobs if k in run], len(stale - run)


def redo_after(plan, key, done_keys, store):
    """After `key` made a new artefact: the jobs that take it as an input and counted as done, but whose check
    now fails and whose record does not count (the store), leave done_keys. -> their keys. PITFALL: a check
    compares a job's artefact with its inputs as they are on disk, so when a run starts, an evaluation of a head
    that is about to be retrained (at another --head-steps, say) passes against the OLD head. Checked again once
    the head is new, it fails and reruns. A rebuilt cache, deterministic, leaves the heads on it done, and a
    rebuilt encoder with the same weights the heads on record."""
    redo = [d for d in plan.jobs if key in plan.jobs[d].deps and d in done_keys and not plan.jobs[d].check()
            and not (store.relpath(d) and store.get(d))]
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


def main(cfg: Config):
    cfg = replace(cfg, runs=canonical_runs(cfg.runs))
    experiments, tasks = parse_list(cfg.only, jobs.EXPERIMENTS, "--only"), parse_list(cfg.task, TASKS + VARIANT_TASKS, "--task", TASKS)
    check_plan_flags(cfg)
    if "main" not in experiments and set(tasks) <= set(VARIANT_TASKS):
        raise cli.UserError(f"--task {cfg.task}: runs the main table only; add --only main")
    if cfg.family not in ("", "diffusion", "regression"):
        raise cli.UserError(f"--family: expected diffusion or regression, got {cfg.family!r}")
    parse_list(cfg.rows, row_names(), "--rows")
    cli.check_range("--jobs", cfg.jobs, 1, 16)
    cli.check_range("--threads", cfg.threads, 0, 64)
    cli.check_writable(cfg.runs)
    report.check_docs_writable(cfg)  # now, not after hours of jobs
    if getattr(cfg, "ray", "") and not (cfg.dry_run or cfg.report):
        importlib.import_module("repro.ray_runner")  # is ray installed? now, not after the plan is built
    ledger_path = os.path.join(cfg.runs, "experiments.json")
    failed = []
    if cfg.dry_run:
        run_jobs(cfg, build_plan(cfg, experiments, tasks), ledger_path)
        return
    if not cfg.report:
        with run_lock(cfg.runs):
            failed = run_jobs(cfg, build_plan(cfg, experiments, tasks), ledger_path)
    print(f"report -> {report.write_all(cfg)}")
    if failed:
        raise cli.UserError(f"{len(failed)} job(s) failed: {', '.join(failed)}; their logs are in "
                             f"{os.path.join(cfg.runs, 'logs')}")


if __name__ == "__main__":
    sys.argv[0] = "python -m repro.experiments"  # argparse names the command in --help as it is typed
    cli.run_main(main, cli.parse_config(RunConfig))
