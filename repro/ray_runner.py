"""The experiment grid on a Ray cluster: `python -m repro.experiments --ray ADDRESS` (experiments.job_pool).

A job is the local runner's: experiments.run_jobs still decides when it starts (once its inputs are done),
builds its command and log file, and writes its ledger entry and record when it ends. Only where its process
runs differs: in a Ray task that asks for the job's threads as its CPUs, on whichever node has them free.
The task writes the log and the artefacts where the command says, so every node must see this checkout, the
working directory and --runs at the same paths (a shared filesystem), and the record cannot tell where the
job ran. Ray is an optional package (requirements-optional.txt); nothing imports this module without --ray.
"""
from __future__ import annotations

import logging
import os
import signal
import subprocess
import sys
import time

import cli

try:
    import ray
except ModuleNotFoundError as e:  # ray itself, or a package it needs
    raise cli.UserError(f"--ray: {e.name} is not installed; pip install -r requirements-optional.txt") from e


def run_job(argv, log, env, cwd, stop_seconds):
    """The task: `python <argv>` in cwd, its output in log, env over the node's environment -> (exit code,
    seconds). A cancel (Ctrl-C or SIGTERM to experiments.py) raises KeyboardInterrupt here: the job gets ONE
    SIGTERM and saves its progress, as experiments.LocalPool.stop does, and is killed after stop_seconds."""
    t0 = time.time()
    with open(log, "w") as fh:
        # a process group of its own, as LocalPool's: a signal to the worker's group never reaches the job
        proc = subprocess.Popen([sys.executable, *argv], stdout=fh, stderr=subprocess.STDOUT, cwd=cwd,
                                env={**os.environ, **env}, process_group=0)
        try:
            while proc.poll() is None:  # not proc.wait(): a cancel would land only once the job ended
                time.sleep(0.2)
        except KeyboardInterrupt:
            proc.send_signal(signal.SIGTERM)
            try:
                proc.wait(timeout=stop_seconds)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
    return proc.returncode, time.time() - t0


class RayPool:
    """experiments.LocalPool's interface on a Ray cluster: a job is a task of `threads` CPUs, and as many run at
    once as the cluster's CPUs hold when the run starts."""

    def __init__(self, address: str, threads: int, stop_seconds: float):
        self.threads, self.stop_seconds = threads, stop_seconds
        local = address == "local"  # a cluster of this machine alone, for the time of this run
        try:
            ray.init(address=address, logging_level=logging.WARNING, log_to_driver=False,
                     **({"include_dashboard": False} if local else {}))
        except ConnectionError as e:
            raise cli.UserError(f"--ray {address}: no Ray cluster found there ({e}); start one with "
                                f"`ray start --head`, or pass --ray local") from e
        except (ValueError, RuntimeError) as e:
            raise cli.UserError(f"--ray {address}: {e}") from e
        cpus = int(ray.cluster_resources().get("CPU", 0))
        if cpus < threads:
            ray.shutdown()
            raise cli.UserError(f"--threads {threads}: the Ray cluster at {address} has {cpus} CPUs")
        self.slots = cpus // threads
        # by value: a worker runs the task without importing this checkout's modules
        ray.cloudpickle.register_pickle_by_value(sys.modules[__name__])
        self.task = ray.remote(run_job).options(num_cpus=threads)
        print(f"Ray cluster at {address}: {cpus} CPUs, up to {self.slots} jobs at once of {threads} thread(s)")

    def start(self, argv, log, env):
        """Send `python <argv>` as a task -> its handle (it runs in this working directory, on any node)."""
        return self.task.remote(argv, log, env, os.getcwd(), self.stop_seconds), log, time.time()

    def poll(self, handle):
        """-> (exit code, seconds) once the task has ended, else None. A task that died itself (its worker, its
        node) counts as a failed job, with Ray's error at the end of its log."""
        ref, log, t0 = handle
        if not ray.wait([ref], timeout=0)[0]:
            return None
        try:
            return tuple(ray.get(ref))
        except ray.exceptions.RayError as e:
            with open(log, "a") as fh:
                fh.write(f"\nray: the task failed: {e}\n")
            return -1, time.time() - t0

    def stop(self, running) -> dict:
        """Cancel the running tasks and wait for each job to save its state -> {key: exit code, None if the
        task had not started}."""
        refs = {k: ref for k, (ref, *_) in running.items()}
        for ref in refs.values():
            ray.cancel(ref)
        ray.wait(list(refs.values()), num_returns=len(refs), timeout=self.stop_seconds + 30)
        out = {}
        for k, ref in refs.items():
            try:
                out[k] = ray.get(ref, timeout=0)[0]
            except ray.exceptions.RayError:  # cancelled before it started, or lost
                out[k] = None
        return out

    def close(self):
        ray.shutdown()  # a local cluster stops; a remote one goes on without this run
