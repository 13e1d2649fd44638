"""Closed-loop headroom of verification (ours): what each of a query's B candidates is worth to the episode.

repro/mechanism.py measures the headroom open loop, against held-out demos. In closed loop the policy's own
executed past is what the verifier reads, and the only honest judge of a candidate is the episode's outcome.
So at one query (control step --branch-at) of every held-out episode, each candidate b of the B is run for
variants.BRANCH_STEPS steps in place of the pick (infer.py --branch-at AT --branch-candidate b), and then the
policy goes on as before. Before the branch the B runs of an episode are the same run (each episode draws
from its own generators), so episode i's candidate b has a value: 1 if the episode then succeeded, else 0.

    time      0 ....... AT ........ AT+8 ............ end
    run b     policy    candidate b  policy (picks)    success? -> value[i, b]

Per episode (those still running at AT), from the B runs:
- random: the mean value over the B, what a random pick is worth;
- pick: the value of the candidate the PTP pick chose (logged by each run; they must agree);
- oracle: the best candidate's value (1 if any succeeded): an upper bound, raised by the outcomes' own noise.
The share of the headroom (random to oracle) the pick captures, with a 95% bootstrap interval over episodes.

    python -m repro.branch_headroom --task lh_square --head runs/verify/lh_square/head_h16_ptp_hideprop_s0.pt \\
        --samples 5 --chunk 1 --method ddim --branch-at 40 --runs runs/verify

Runs the B evaluations that are missing (each an eval_..._branch<AT>c<b> file of its own, so a stopped run
keeps those done), then writes runs/<task>/branch_<head>_<B>_at<AT>.json and prints the summary.
"""
from __future__ import annotations

import json
import os
import re
import sys
from dataclasses import asdict, fields, replace

import torch

import cli
import infer
import variants
from repro import jobs
from repro.mechanism import captured


def branch_evals(cfg: infer.Config) -> list:
    """The B branch runs of cfg (one per candidate): each read from its eval file when it exists with this
    configuration, else evaluated now -> [summary of candidate 0, ..., B-1]."""
    if cfg.branch_at < 0:
        raise cli.UserError("--branch-at: give the control step of the query to branch at, e.g. --branch-at 40")
    out = []
    for b in range(cfg.samples):
        run = replace(cfg, branch_candidate=b)
        path = infer.output_stem(run, infer.head_name_of(infer.head_path(run))) + ".json"
        done = json.load(open(path)) if os.path.exists(path) else None
        out.append(done if done and done["config"] == asdict(run) else infer.evaluate(run))
    return out


def headroom(evals, seed: int = 0) -> dict:
    """The B branch runs' summaries -> values (n, B), the PTP pick (n,), and random / pick / oracle success, the
    pick's share of the headroom [share, low, high] over the n episodes still running at the branch."""
    picks = [e["branch"]["ptp_pick"] for e in evals]
    if any(p != picks[0] for p in picks):
        raise cli.UserError("the branch runs disagree on the PTP pick at the branch, so they differ before it: "
                            "rerun them with the same head, encoder, seed and flags")
    keep = [i for i, p in enumerate(picks[0]) if p is not None]  # episodes still running at the branch
    values = torch.tensor([[float(e["episodes"][i]["success"]) for e in evals] for i in keep])  # (n, B)
    pick = torch.tensor([picks[0][i] for i in keep], dtype=torch.long)                         # (n,)
    picked, rand, best = values[torch.arange(len(keep)), pick], values.mean(1), values.max(1).values
    g = torch.Generator().manual_seed(seed)
    return {"episodes": len(keep), "ended_before": len(picks[0]) - len(keep), "samples": len(evals),
            "random": float(rand.mean()), "pick": float(picked.mean()), "oracle": float(best.mean()),
            "decisive": int((values.max(1).values != values.min(1).values).sum()),  # episodes a candidate decides
            "captured": captured(1 - picked, 1 - rand, 1 - best, g) if len(keep) else None,
            "values": values.tolist(), "ptp_pick": pick.tolist()}


BRANCH_FILE = re.compile(r"(?P<dir>.*/)eval_(?P<stem>.+)_branch(?P<at>\d+)c(?P<b>\d+)(?P<rest>.*)\.json$")


def recorded_groups(records: dict) -> dict:
    """The records of branch runs (by-hand evaluations, {relpath: record}) -> {(folder, eval stem, step, flags
    after it): [(relpath, record) of candidate 0, ..., B-1]} for the complete groups, in name order."""
    groups = {}
    for rel, rec in sorted(records.items()):
        m = BRANCH_FILE.match(rel)
        if m and rec.get("outcome", {}).get("branch"):
            groups.setdefault((m["dir"], m["stem"], int(m["at"]), m["rest"]), {})[int(m["b"])] = rel, rec
    complete = lambda g: 0 in g and set(g) == set(range(g[0][1]["outcome"]["config"]["samples"]))
    return {k: [g[b] for b in range(len(g))] for k, g in groups.items() if complete(g)}


def command_of(cfg: dict) -> str:
    """An evaluation's config (any of the B) -> the branch_headroom command that makes its group: infer.py's flags
    as the records spell them (jobs.eval_args), less the candidate, which this command runs through."""
    known = {k: v for k, v in cfg.items() if k in {f.name for f in fields(infer.Config)}}
    argv = jobs.eval_args(replace(infer.Config(**known), branch_candidate=infer.Config.branch_candidate))
    return " ".join(["python -m repro.branch_headroom", *argv[1:]])


def result_text(res) -> str:
    """headroom's result in words, as the report and main say it."""
    share = res["captured"]
    return (f"{res['episodes']} episodes still running there, {res['decisive']} of them decided by the candidate run; "
            f"success of a random candidate {res['random']:.3f}, of the pick {res['pick']:.3f}, of the best "
            f"{res['oracle']:.3f}" + (f"; the pick captures {share[0]:+.0%} of the headroom (95% CI {share[1]:+.0%} "
                                      f"to {share[2]:+.0%})" if share else ""))


def report_lines(R) -> list:
    """The results document's lines: one per complete group of branch runs among the records (R.used notes them)."""
    lines = []
    for (_, stem, at, _), group in recorded_groups(R.store.all).items():
        rels, recs = zip(*group)
        res, cfg = headroom([r["outcome"] for r in recs]), recs[0]["outcome"]["config"]
        R.used += rels
        lines.append(f"- `{stem}`, {infer.sampler_name(cfg['method'], cfg['denoise_steps'], cfg['eta']).upper()}, "
                     f"chunk {cfg['chunk']}, branch at step {at}: {result_text(res)} (`{command_of(cfg)}`)\n")
    if not lines:
        return []
    return ["\nThe closed-loop headroom, by branching (`repro/branch_headroom.py`): at one query of every held-out "
            f"episode each of the B candidates is run for {variants.BRANCH_STEPS} steps in place of the pick, then "
            "the policy goes on as before; a candidate's value is whether its episode then succeeded. Random is the "
            "mean value over the B, the pick the value of the PTP pick's candidate, the best the oracle's (raised by "
            "the outcomes' own noise):\n\n" + "".join(lines)]


def main(cfg: infer.Config) -> dict:
    infer.check_config(cfg)
    res = headroom(branch_evals(cfg))
    stem = os.path.join(cfg.runs, cfg.task, f"branch_{infer.head_name_of(infer.head_path(cfg))}_{cfg.samples}"
                                           f"_at{cfg.branch_at}")
    cli.atomic_write_bytes(stem + ".json", json.dumps({"config": asdict(cfg), **res}, indent=1).encode())
    print(f"{cfg.task}, branch at step {cfg.branch_at}, B = {cfg.samples}: {result_text(res)} -> {stem}.json")
    return res


if __name__ == "__main__":
    sys.argv[0] = "python -m repro.branch_headroom"
    cli.run_main(main, cli.parse_config(infer.Config, description=__doc__.split("\n")[0]))
