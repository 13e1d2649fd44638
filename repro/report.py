"""docs/results.md and its figures, from the artefacts experiments.py planned (nothing here trains or runs).

Each number is read from an artefact that is CURRENT (its job's hash check passes); anything missing
or stale is shown as "—" with the command that makes it, so the report never mixes old and new runs.
write() builds it one section at a time; python -m repro.experiments calls it after its jobs.

With --pairs it compares any evaluations of the same held-out seeds episode by episode instead, the
paired counts the README quotes beside its tables. From the repository root:

    python -m repro.report                   # rewrite docs/results.md from what exists under runs/
    python -m repro.report --runs runs_b64 --head-batch 64 --docs /tmp/docs_b64   # another run's report
    python -m repro.report --only diagnostic  # rewrite section 7 alone, keep the others as they stand
    python -m repro.report --pairs runs/lh_square/eval_h16_ptp_s0_1.json:runs/lh_square/eval_h16_noptp_s0_1.json
"""
from __future__ import annotations

import collections
import math
import os
import platform
import re
import sys
import time
from dataclasses import dataclass, field, replace

import numpy as np
import torch

import cli
import data
import head
import infer
import predictability
from repro import jobs, plots
from repro.jobs import (ABLATION_RUNS, BUDGET_TASKS, CACHED_STEPS, CLOSED_LOOP_SAMPLER, DEFAULT_SAMPLER,
                        ENCODER_DROPOUT_RUNS, EXPERIMENTS,
                        MAIN, REPORT_SEEDS, SAMPLES, SCALE_DECODER, SCALE_DROPOUT, SCALE_NUISANCE, TASKS,
                        UNCACHED_STEPS, UNDER_TRAINED_STEPS, VARIANT_TASKS, VERIFY_SEEDED, VERIFY_SETTINGS, budget_name,
                        budget_recipes, build_plan, canonical_runs, check_plan_flags, head_args, head_file, read_json,
                        scale_settings)

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))  # the repository: docs/ lives there

PAPER = {  # the paper's Table 1: success rate, mean ± std over 3 seeds (arXiv 2505.09561)
    "Diffusion PTP": {"square": "0.89 ± 0.01", "lh_square": "0.93 ± 0.02", "lh_aloha": "0.98 ± 0.01"},
    "Diffusion no-PTP": {"square": "0.17 ± 0.01", "lh_square": "0.03 ± 0.02", "lh_aloha": "0.20 ± 0.19"},
    "Diffusion no-history": {"square": "0.79 ± 0.06", "lh_square": "0.12 ± 0.05", "lh_aloha": "0.28 ± 0.04"},
    "Regression PTP": {"square": "0.74 ± 0.02", "lh_square": "0.90 ± 0.05", "lh_aloha": "0.99 ± 0.02"},
    "Regression no-PTP": {"square": "0.78 ± 0.03", "lh_square": "0.89 ± 0.01", "lh_aloha": "1.00 ± 0.00"},
    "Regression no-history": {"square": "0.19 ± 0.01", "lh_square": "0.00 ± 0.00", "lh_aloha": "0.43 ± 0.03"},
}
TASK_TITLE = {"lh_aloha": "LH ALOHA", "lh_square": "LH Square", "square": "Square", "lh_aloha_region": "LH ALOHA region"}


class Results:
    """Look-ups into the plan's evaluations; only current artefacts count."""

    def __init__(self, plan):
        self.plan, self._ok = plan, {}

    def current(self, key):
        if key not in self._ok:
            self._ok[key] = bool(self.plan.jobs[key].check())
        return self._ok[key]

    def find(self, **want):
        for e in self.plan.evals:
            if all(e[k] == v for k, v in want.items()):
                return e
        return None

    def get(self, **want):
        """-> the eval JSON (with "_stem", "_command") or None when missing or stale. Its head must be current too:
        an eval of a head trained at another --head-steps or --head-batch than the plan's does not count."""
        e = self.find(**want)
        if e is None or not self.current(e["key"]) or not self.current(e["head_key"]):
            return None
        res = read_json(e["stem"] + ".json")
        return res and {**res, "_stem": e["stem"], "_command": self.plan.jobs[e["key"]].command}

    def rate(self, **want):
        res = self.get(**want)
        return None if res is None else res["success_rate"]

    def head_seconds(self, head_key):
        if not self.current(head_key):
            return None
        ck = torch.load(self.plan.jobs[head_key].artefact, map_location="cpu", weights_only=False)
        return ck.get("train_seconds")


def cell(res):
    if res is None:
        return "—"
    k = sum(e["success"] for e in res["episodes"])
    lo, hi = res["ci95"]
    return f"{res['success_rate']:.2f} ({k}/{len(res['episodes'])}, CI {lo:.2f}–{hi:.2f})"


def seeds_cell(results):
    """Several training seeds: mean ± std of the rates, and the interval of all their episodes pooled."""
    results = [r for r in results if r]
    if not results:
        return "—"
    if len(results) == 1:
        return cell(results[0])
    rates = [r["success_rate"] for r in results]
    k, n = sum(sum(e["success"] for e in r["episodes"]) for r in results), sum(len(r["episodes"]) for r in results)
    lo, hi = infer.wilson(k, n)
    each = ", ".join(f"{r:.2f}" for r in rates)
    return f"{np.mean(rates):.2f} ± {np.std(rates):.2f} ({len(rates)} seeds: {each}; pooled CI {lo:.2f}–{hi:.2f})"


def discordant(a, b):
    """Two evals of the same held-out seeds, paired by seed -> (episodes only a solves, episodes only b solves)."""
    sa, sb = ({e["seed"]: bool(e["success"]) for e in r["episodes"]} for r in (a, b))
    if set(sa) != set(sb):
        raise ValueError("the two evaluations ran different initial states; they cannot be paired")
    return sum(sa[s] and not sb[s] for s in sa), sum(sb[s] and not sa[s] for s in sa)


def sign_test(wins, losses):
    """Two-sided exact sign test on the discordant pairs (the episodes both or neither solve carry no
    information about which policy is better): P(a split at least this uneven | both equally good)."""
    n = wins + losses
    return min(1.0, 2 * sum(math.comb(n, k) for k in range(min(wins, losses) + 1)) / 2 ** n) if n else 1.0


def paired_line(pairs):
    """[(a, b), ...] eval pairs -> 'mean gain +x pts, discordant w:l, sign test p = ...' (a against b)."""
    pairs = [(a, b) for a, b in pairs if a and b]
    if not pairs:
        return "—"
    w, l = map(sum, zip(*(discordant(a, b) for a, b in pairs)))
    gain = 100 * np.mean([a["success_rate"] - b["success_rate"] for a, b in pairs])
    evals = "1 paired eval" if len(pairs) == 1 else f"{len(pairs)} paired evals"
    p = sign_test(w, l)
    return f"{evals}, mean gain {gain:+.1f} pts, discordant episodes {w}:{l}, sign test " \
           + (f"p = {p:.3f}" if p >= 0.001 else "p < 0.001")


VERIFY_COMPARISONS = ("PTP pick against random pick", "PTP pick against B = 1 (plain sampling; at B = 5 the paper "
                      "reports about +5%)", "Control, random pick against B = 1 (the same policy in distribution: "
                      "any gap is noise)")


ABLATION_COLUMNS = (  # (label, which eval at head seed 0 (other seeds: _s<N>), in the --no-ptp encoder's runs?)
    ("full PTP", dict(name="h16_ptp_s0", chunk=8), False), ("encoder-PTP", dict(name="h16_noptp_s0", chunk=8), False),
    ("decoder-PTP", dict(name="h16_ptp_s0", chunk=8), True),
    ("PTP chunk 1", dict(name="h16_ptp_s0", chunk=1), False), ("no-PTP chunk 1", dict(name="h16_noptp_s0", chunk=1), False),
    ("2 frames chunk 1", dict(name="h2_ptp_s0", chunk=1), False),
    ("PTP + past actions", dict(name="h16_ptp_pa_s0", chunk=8), False),
    ("no-PTP + past actions", dict(name="h16_noptp_pa_s0", chunk=8), False))
A3_COLUMNS = ("full PTP", "encoder-PTP", "PTP + past actions", "no-PTP + past actions")  # A.3's pair, the plain one
ABLATION_PAIRS = (  # (a, b, what the pair tests), the labels of section 6's columns; a against b
    ("decoder-PTP", "full PTP", "A.1: PTP in the head only"), ("encoder-PTP", "full PTP", "A.1: PTP in the encoder only"),
    ("PTP chunk 1", "full PTP", "A.2: closed loop, PTP"), ("no-PTP chunk 1", "encoder-PTP", "A.2: closed loop, no-PTP"),
    ("no-PTP chunk 1", "PTP chunk 1", "A.2: does PTP matter in closed loop"),
    ("2 frames chunk 1", "PTP chunk 1", "A.2: history in closed loop"),
    ("PTP + past actions", "full PTP", "A.3: past actions, PTP"),
    ("no-PTP + past actions", "encoder-PTP", "A.3: past actions, no-PTP"),
    ("no-PTP + past actions", "PTP + past actions", "A.3: does PTP matter with past actions"))


def verify_pairs(got, samples):
    """One verification setting's evals {"ptp": [eval at each B of samples], "random": [same]} (B = 1 is plain
    sampling, read from "ptp") -> {comparison: {which B: [(a, b) evals on the same seeds]}}, VERIFY_COMPARISONS
    in order: the paper's control (the PTP pick against a random pick among the same B), what verifying buys
    over plain sampling, and a control that can only show noise: a random pick among B samples IS the B = 1
    policy in distribution. The PTP-random pairs pool every B > 1 (each B has evals of its own); the pairs
    against B = 1 stay one B each: pooled, the one B = 1 eval would count each of its episodes once per B."""
    b1, ptp, rnd = got["ptp"][0], got["ptp"][1:], got["random"][1:]
    per_b = lambda evals: {budgets_label([b]): [(r, b1)] for b, r in zip(samples[1:], evals)}
    return dict(zip(VERIFY_COMPARISONS, ({budgets_label(samples[1:]): list(zip(ptp, rnd))}, per_b(ptp), per_b(rnd))))


def budgets_label(budgets) -> str:
    """(3, 5, 10) -> 'B = 3, 5, 10': how section 4 names the budgets a line or an outcome row pools."""
    return f"B = {', '.join(map(str, budgets))}"


def groups_line(groups) -> str:
    """{which B: [(a, b) eval pairs]} -> one paired_line, or one per group with its name."""
    if len(groups) == 1:
        return paired_line(next(iter(groups.values())))
    return "; ".join(f"{g}: {paired_line(pairs)}" for g, pairs in groups.items())


def outcome_table(evals, first="policy"):
    """{policy: [eval JSON or None, ...]} -> how their episodes ended, every eval pooled: one column per
    outcome (envs.py's Env.outcome, recorded by infer.py), success first, then the commonest."""
    counts = {k: collections.Counter(e.get("outcome", "not recorded") for r in rs if r for e in r["episodes"])
              for k, rs in evals.items()}
    total = sum(counts.values(), collections.Counter())
    kinds = sorted(total, key=lambda k: (k != "success", -total[k], k))
    rows = [[label, sum(c.values())] + [c[k] or "" for k in kinds] for label, c in counts.items() if c]
    return table([first, "episodes"] + kinds, rows) if rows else "—"


def gif_links(res, rel):
    """The first success and failure GIF an evaluation wrote, as markdown links relative to results.md."""
    if res is None:
        return ""
    out = []
    for kind in ("success", "fail"):
        for i in range(8):
            path = f"{res['_stem']}_ep{i}_{kind}.gif"
            if os.path.exists(path):
                out.append(f"[{kind}]({os.path.relpath(path, rel)})")
                break
    return " ".join(out)


def table(header, rows):
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    return "\n".join(lines + ["| " + " | ".join(str(c) for c in r) + " |" for r in rows])


def experiment_time(R, ledger, exp, task):
    """Minutes of this experiment's own jobs on this task that are done (a job not run yet, or whose artefact
    is stale, counts nowhere): the ledger's wall time of each job, else (a model trained by hand, outside
    experiments.py) the training time its checkpoint records. -> (seconds, done, untimed)."""
    total, done, untimed = 0.0, 0, 0
    for k, job in R.plan.jobs.items():
        if job.experiment != exp or f"/{task} " not in k or not R.current(k):  # the check the tables made, cached
            continue
        done += 1
        if k in ledger.get("jobs", {}):
            total += ledger["jobs"][k]["seconds"]
            continue
        path = job.artefact
        ck = torch.load(path, map_location="cpu", weights_only=False) if path and os.path.exists(path) else None
        if ck and ck.get("train_seconds"):
            total += ck["train_seconds"]
        else:
            untimed += 1
    return total, done, untimed


@dataclass
class Doc:
    """What every section reads: the plan's current results, the artefacts' folder and where the figures go."""
    R: Results
    plan: object
    out: str   # the folder of results.md and its figures

    @property
    def cfg(self):
        return self.plan.cfg

    def fig(self, name):
        return os.path.join(self.out, f"fig_{name}.png")


def docs_dir(cfg) -> str:
    """--docs, or the repository's docs/ (wherever the command runs from): the results document has one home."""
    return cfg.docs or os.path.join(ROOT, "docs")


def check_docs_writable(cfg):
    try:
        cli.check_writable(docs_dir(cfg))
    except cli.UserError:
        raise cli.UserError(f"cannot write to {docs_dir(cfg)}; pass a writable --docs folder")


def write_all(cfg) -> str:
    """The report of every experiment and task, at least the paper's REPORT_SEEDS head seeds (what is missing
    says so), from what exists under cfg.runs -> the path of results.md."""
    return write(cfg, full_plan(cfg), os.path.join(cfg.runs, "experiments.json"))


def full_plan(cfg):
    """Every experiment's jobs on every task, at least REPORT_SEEDS head seeds: what the report can show."""
    return build_plan(replace(cfg, seeds=max(cfg.seeds, REPORT_SEEDS), family="", rows=""), EXPERIMENTS,
                      TASKS + VARIANT_TASKS)


def write(cfg, plan, ledger_path) -> str:
    """Write results.md and its figures into docs_dir(cfg), one section after another -> the file's path."""
    doc = Doc(Results(plan), plan, docs_dir(cfg))
    ledger = read_json(ledger_path) or {}
    md = header(doc)
    for _, section, _ in SECTIONS:
        md += section(doc)
    md += wall_times(doc, ledger) + every_command(plan)
    path = os.path.join(doc.out, "results.md")
    cli.atomic_write_bytes(path, "\n".join(md).encode())
    return path


def every_command(plan) -> list:
    return ["\n## Every command\n\n```\n" + "\n".join(j.command for j in plan.jobs.values()) + "\n```\n"]


def rewrite_sections(cfg, only) -> str:
    """Rewrite the sections of the experiments in `only` (and the list of commands, which the plan alone
    makes) inside the existing results.md, and keep every other section as it stands: after rerunning one
    experiment on a machine that lacks the others' artefacts. The header says which sections were rewritten
    when. -> the file's path."""
    path = os.path.join(docs_dir(cfg), "results.md")
    try:
        old = open(path).read()
    except OSError:
        raise cli.UserError(f"--only: {path} does not exist; run `python -m repro.report` without --only first")
    blocks = re.split(r"(?m)^(?=## )", old)  # [header, "## 1. ...", "## 1b. ...", ...]
    chosen = [(section, heading) for exp, section, heading in SECTIONS if exp in only]
    order = [h for _, _, h in SECTIONS] + ["## Wall time", "## Every command"]  # the document's
    for heading in ["## Every command"] + [h for _, h in chosen] + ["## Wall time"]:  # all before any figure
        at = [i for i, b in enumerate(blocks) if b.startswith(heading)]
        if len(at) > 1 or not at and heading == "## Every command":
            raise cli.UserError(f"--only: {path} has no single section '{heading}' to rewrite; run "
                                f"`python -m repro.report` without --only to write the whole document")
        if not at:  # a section the document predates: an empty block where it belongs, before the next one it has
            later = order[order.index(heading) + 1:]
            blocks.insert(next(i for i, b in enumerate(blocks) if any(b.startswith(h) for h in later)), heading)
    plan = full_plan(cfg)
    doc = Doc(Results(plan), plan, docs_dir(cfg))
    new = {heading: "\n".join(section(doc)).lstrip("\n") + "\n" for section, heading in chosen}
    wall = next((b for b in blocks if b.startswith("## Wall time")), "")
    new["## Wall time"] = "\n".join(wall_times(doc, read_json(os.path.join(cfg.runs, "experiments.json")) or {},
                                                 only, wall)).strip("\n") + "\n\n"
    new["## Every command"] = "\n".join(every_command(plan)).lstrip("\n")
    for heading, text in new.items():
        blocks[next(i for i, b in enumerate(blocks) if b.startswith(heading))] = text
    titles = " and ".join(f"'{text.splitlines()[0][3:]}'" for text in new.values() if text.strip())  # 1b: none
    note = (ONLY_NOTE.format(",".join(only)) + f"{titles} on {time.strftime('%Y-%m-%d %H:%M')} ({platform.machine()}, "
            f"{os.cpu_count()} cores) from the artefacts then under `{cfg.runs}/`; the other sections are as the "
            f"header's run wrote them. {encoders_line(cfg.runs)}\n")
    kept = [line for line in blocks[0].splitlines(keepends=True) if not superseded(line, only)]
    blocks[0] = re.sub(r"\n{3,}", "\n\n", "".join(kept)).rstrip("\n") + "\n\n" + note + "\n"  # no gap where it was
    cli.atomic_write_bytes(path, "".join(blocks).encode())
    return path


ONLY_NOTE = "`python -m repro.report --only {}` rewrote "  # how the header's note of a --only run begins


def superseded(line, only) -> bool:
    """Is this header line the note of an earlier `report --only` whose sections `only` rewrites again?"""
    before, after = ONLY_NOTE.split("{}")
    m = re.match(re.escape(before) + r"([\w,]+)" + re.escape(after), line)
    return bool(m) and set(m.group(1).split(",")) <= set(only)


def header(doc) -> list:
    cfg = doc.cfg
    return [f"# Results\n\nWritten by `python -m repro.report` on {time.strftime('%Y-%m-%d %H:%M')} "
            f"({platform.machine()}, {os.cpu_count()} cores, torch {torch.__version__}). Every number below is "
            f"read from a current artefact under `{cfg.runs}/`; `—` means not run yet (`python -m repro.experiments "
            f"--dry-run` lists what is missing). Success rates are over {cfg.episodes} held-out episodes, seeds "
            f"1,000,000 + i, the SAME seeds for every policy of a task (paired); CI = 95% Wilson interval. "
            f"{encoders_line(cfg.runs)}\n"]


def encoders_line(runs) -> str:
    """Which encoder each task's heads sit on (its hash, and the torch threads that trained it): two runs of
    the same command at other thread counts give other encoders, and the heads' results move with them."""
    got = []
    for task in TASKS + VARIANT_TASKS:
        path = os.path.join(runs, task, "encoder.pt")
        if os.path.exists(path):
            n = (jobs.load_checkpoint(path) or {}).get("torch_threads")
            threads = f"{n} torch thread{'s' * (n != 1)}" if n else "threads not recorded"
            got.append(f"{task} `{cli.file_hash(path)}` ({threads})")
    return f"Encoders (file hash): {', '.join(got)}." if got else "No encoder trained yet."


def main_results(doc, tasks=TASKS) -> dict:
    """{(row label, task): [eval JSON or None for each head seed]} of the main table."""
    R, cfg = doc.R, doc.cfg
    return {(label, task): [R.get(task=task, exp="main", name=plan_name(doc.plan, task, kw, s), samples=1,
                                  chunk=8) for s in range(cfg.seeds)]
            for label, kw in MAIN for task in tasks}


def main_table(doc) -> list:
    """Section 1: the paper's Table 1, ours beside the paper's, with the PTP / no-PTP pairs and a figure."""
    cfg, main_res = doc.cfg, main_results(doc)
    sampler = infer.sampler_name(*DEFAULT_SAMPLER).upper()
    md = [f"## 1. Main table (paper Table 1): history 16, chunk 8, one sample per query ({sampler} sampling "
          f"for the diffusion heads), heads trained {cfg.head_steps} steps at lr {head.Config.lr:g}, batch "
          f"{cfg.head_batch}\n"]
    rows, groups = [], {TASK_TITLE[t]: {} for t in TASKS}
    for label, _ in MAIN:
        row = [label]
        for task in TASKS:
            res = main_res[label, task]
            row += [seeds_cell(res), PAPER.get(label, {}).get(task, "—")]
            rates = [r["success_rate"] for r in res if r]
            groups[TASK_TITLE[task]][label] = float(np.mean(rates)) if rates else None
        rows.append(row)
    md.append(table(["method"] + [f"{TASK_TITLE[t]} {w}" for t in TASKS for w in ("(ours)", "(paper)")], rows))
    refs = {TASK_TITLE[t]: {m: float(PAPER[m][t].split(" ± ")[0]) for m in PAPER} for t in TASKS}
    plots.bars(doc.fig("main"), "Main table: success rate (bars: ours; black ticks: the paper)", groups, refs=refs)
    md.append("\nPTP against no-PTP, each training seed's two heads paired by held-out seed (the episodes only "
              "one of them solves decide a sign test):\n")
    for family in ("Diffusion", "Regression"):
        for task in TASKS:  # seed s of the PTP head against seed s of the no-PTP head
            pairs = zip(main_res[f"{family} PTP", task], main_res[f"{family} no-PTP", task])
            md.append(f"- {family}, {TASK_TITLE[task]}: {paired_line(pairs)}")
    md.append(f"\n![main table](fig_main.png)\n\nTraining seeds: a cell with ± is the mean ± std (numpy's, over "
              f"seeds) of the head seeds that exist, 0 to {cfg.seeds - 1}; a cell without is one seed (the paper: "
              f"3 seeds). One encoder per task (seed 0) is shared by all heads. How each policy succeeds and fails "
              f"(first episodes of its eval; each evaluation writes these GIFs under runs/, which git ignores: "
              f"the links open in the checkout that ran it, and assets/ keeps the README's few):\n")
    rows = [[label] + [gif_links(main_res[label, t][0], doc.out) for t in TASKS] for label, _ in MAIN]  # seed 0's
    md.append(table(["method"] + [TASK_TITLE[t] for t in TASKS], rows))
    md.append("\nHow the episodes ended, every head seed pooled (`outcome` in envs.py, read at the end of each "
              "episode). The memory failures are the cube put down on the WRONG side and the nut at the WRONG peg; "
              "the others are manipulation failures.\n")
    for task in TASKS:
        md.append(f"**{TASK_TITLE[task]}**:\n\n" + outcome_table({label: main_res[label, task] for label, _ in MAIN})
                  + "\n")
    return md


def variant_section(doc) -> list:
    """Section 1b: the main table's rows on lh_aloha_region (the paper code's LH ALOHA), where they were run."""
    res = main_results(doc, VARIANT_TASKS)
    lh = main_results(doc, ("lh_aloha",))
    md = []
    for task in VARIANT_TASKS:
        labels = [label for label, _ in MAIN if any(res[label, task])]
        if not labels:
            continue
        md.append(f"\n## 1b. {TASK_TITLE[task]}: the paper code's LH ALOHA\n\nThe cube starts anywhere in one "
                  f"20 x 20 cm region and goes back to the nearer of two targets at its ends (within 5 cm, after "
                  f"being carried 15 cm away); the two modes meet under the meeting point. `python -m "
                  f"repro.experiments --only main --task {task} --rows ...` trains the rows shown, on an encoder "
                  f"of its own, and `lh_aloha`'s cells stand beside them.\n")
        md.append(table(["method", f"{TASK_TITLE[task]} (ours)", "LH ALOHA (ours)", "LH ALOHA (paper)"],
                        [[label, seeds_cell(res[label, task]), seeds_cell(lh[label, "lh_aloha"]),
                          PAPER.get(label, {}).get("lh_aloha", "—")] for label in labels]))
        md.append("\nPaired by held-out seed, PTP against the paper's no-PTP: "
                  + paired_line(zip(res["Diffusion PTP", task], res["Diffusion no-PTP", task])) + "\n")
        md.append("How the episodes ended (the memory failure: the cube put down at the WRONG target):\n\n"
                  + outcome_table({label: res[label, task] for label in labels}) + "\n")
    return md


MECHANISM_COLUMNS = ["past", "random past", "chunk", "chunk, past given", "reliance"]
MECHANISM_KEYS = ("past_mse", "random_past_mse", "chunk_mse", "chunk_mse_past_given", "reliance")


def mechanism_cells(doc, task, name, runs=None, keys=MECHANISM_KEYS) -> list:
    """A head's entry in runs/<task>/mechanism.json as cells of its keys (MECHANISM_COLUMNS' by default); dashes
    unless it was measured on the head file that is there now."""
    runs = runs or doc.cfg.runs
    r = ((read_json(os.path.join(runs, task, "mechanism.json")) or {}).get("results", {})).get(name)
    path = os.path.join(runs, task, f"head_{name}.pt")
    if not (r and os.path.exists(path) and r.get("head_hash") == cli.file_hash(path)):
        return ["—"] * len(keys)
    fmt = lambda v: "—" if v is None else f"{v:.4f}"
    return [fmt(r[k]) if k in r else "—" for k in keys]


def mechanism_section(doc) -> list:
    """The past slots and the executed chunk of each main-table head (seed 0), from runs/<task>/mechanism.json."""
    md = ["\n## The mechanism: what the past slots hold, and the executed chunk\n\nOn held-out expert "
          "demonstrations (`python -m repro.mechanism --task T`: seeds 2,000,000 + i, every 6th frame's window, "
          "DDPM, one sample), the mean squared error in normalised action units of the past tokens against the "
          "true past actions (`random`: another window's true past, what knowing nothing scores), of the "
          "executed chunk against the expert's next 8 actions, and of that chunk when the past slots are "
          "given the true past actions noised to each denoising step (the no-PTP training input). `reliance`: "
          "the current and future tokens' training loss with pure noise in the past slots, over the loss with "
          "the noised true past (1: the past inputs are ignored).\n"]
    for task in TASKS + VARIANT_TASKS:
        rows = [[label] + mechanism_cells(doc, task, plan_name(doc.plan, task, kw, 0)) for label, kw in MAIN]
        rows = [row for row in rows if set(row[1:]) != {"—"}]  # a head not measured (or not trained) has no row
        if rows:
            md.append(f"**{TASK_TITLE[task]}**:\n\n" + table(["head"] + MECHANISM_COLUMNS, rows) + "\n")
        else:
            md.append(f"**{TASK_TITLE[task]}**: — (`python -m repro.mechanism --task {task}`)\n")
        md += past_given_lines(doc, task, [plan_name(doc.plan, task, dict(MAIN)["Diffusion no-PTP"], s)
                                           for s in range(doc.cfg.seeds)])
    return md + verify_gain_lines(doc)


def verify_gain_lines(doc) -> list:
    """What verification can pick among B candidates on the mechanism's held-out windows, for every head measured."""
    rows = []
    for task in TASKS + VARIANT_TASKS:
        got = (read_json(os.path.join(doc.cfg.runs, task, "mechanism.json")) or {}).get("results", {})
        for name, r in sorted(got.items()):
            path = os.path.join(doc.cfg.runs, task, f"head_{name}.pt")
            if "verify" in r and os.path.exists(path) and r.get("head_hash") == cli.file_hash(path):
                v = r["verify"]
                rows.append([TASK_TITLE[task], name, v["samples"]] + [f"{v[k]:.4f}" for k in (
                    "chunk_mse_picked", "chunk_mse_random", "chunk_mse_best")] + [f"{v['score_chunk_r']:+.2f}"])
    if not rows:
        return []
    return ["\nWhat verification can pick, on the same windows: B candidates each, and the executed chunk's error "
            "of the candidate whose past tokens best match the true past (`picked`), of a random candidate "
            "(`random`, the mean) and of the best one (`best`, an oracle); `r` is how well the verification score "
            "ranks the candidates' chunks (Pearson, per window, averaged; 0: not at all).\n",
            table(["task", "head", "B", "picked", "random", "best", "r"], rows) + "\n"]


def past_given_lines(doc, task, names, exp="main", runs=None) -> list:
    """No-PTP heads evaluated with `infer.py --past-given` against their plain evaluations, where run: one line
    per head, and the heads pooled when there are several. Success that comes back when the past slots get the
    executed actions is the train/test gap's."""
    runs, lines, pairs = runs or doc.cfg.runs, [], []
    for name in names:
        path, plain = os.path.join(runs, task, f"head_{name}.pt"), doc.R.get(task=task, exp=exp, name=name, runs=runs)
        given = read_json(os.path.join(runs, task, f"eval_{name}_1_pastgiven.json"))
        if not (given and plain and os.path.exists(path) and given.get("head_hash") == cli.file_hash(path)):
            continue
        cmd = f"python infer.py --task {task} --head {path} --samples 1 --past-given"
        lines.append(f"`{name}` with its past slots given the executed actions (`{cmd}`): {cell(given)}, against "
                     f"{cell(plain)} without; given against plain, {paired_line([(given, plain)])}.\n")
        pairs.append((given, plain))
    if len(pairs) > 1:
        lines.append(f"{TASK_TITLE[task]}, these {len(pairs)} heads pooled, given against plain: "
                     f"{paired_line(pairs)}.\n")
    return lines


def predictability_section(doc) -> list:
    """Section 2: eps_expert / eps_policy of every main-table head and the half-PTP one, from predictability.json."""
    R, runs = doc.R, doc.cfg.runs
    md = ["\n## 2. Action predictability (paper Fig. 2 / 5): eps_expert / eps_policy\n\nA 2-layer MLP predicts "
          "a_t from the K previous actions (predictability.py); error on held-out episodes. Ratio > 1: more "
          "predictable than the expert (copycat); < 1: weaker temporal dependency. Paper: no-PTP 10-100x "
          "below the expert, full PTP about 1.\n"]
    groups = {}
    for task in TASKS:
        pj = read_json(os.path.join(runs, task, "predictability.json"))
        key = f"{runs}/{task} predictability"
        if not pj or key not in doc.plan.jobs or not R.current(key):
            md.append(f"- {TASK_TITLE[task]}: — (`python -m repro.experiments --only predictability --task {task}`)\n")
            continue
        rows = [["expert demos", "—"] + [f"{pj['expert']['eps'][str(k)]:.5f} / 1.00" for k in pj["windows"]]]
        groups[TASK_TITLE[task]] = {}
        for f, r in pj["rollouts"].items():
            name, res = rollout_eval(runs, task, f)
            rows.append([name, f"{res['success_rate']:.2f}" if res else "?"] +
                        [f"{r['eps'][str(k)]:.5f} / {r['ratio'][str(k)]:.2f}" for k in pj["windows"]])
            groups[TASK_TITLE[task]][name.rsplit("_s0", 1)[0]] = r["ratio"][str(pj["windows"][-1])]
        md.append(f"**{TASK_TITLE[task]}** (eps / ratio; `python -m repro.experiments --only predictability --task "
                  f"{task}`):\n")
        md.append(table(["actions", "success"] + [f"K={k}" for k in pj["windows"]], rows) + "\n")
        md += predictability_by_hand(runs, task)
    if groups:
        ymax = max([v for g in groups.values() for v in g.values()] + [1.0]) * 1.15
        plots.bars(doc.fig("predictability"), "Predictability ratio eps_expert/eps_policy (K=15; dashed: the expert)",
                   groups, ylabel="ratio", ymax=ymax, hline=1.0)
        md.append("![predictability](fig_predictability.png)\n")
    return md


def rollout_eval(runs, task, f):
    """A rollouts file named in a predictability.json (spelled as on the command line that ran) -> (its eval's
    name, e.g. h16_ptp_s0_1, and the eval's JSON under runs/<task>/, or None)."""
    stem = os.path.basename(f)[:-len(".npz")]
    return stem[len("eval_"):], read_json(os.path.join(runs, task, stem + ".json"))


def predictability_by_hand(runs, task) -> list:
    """Every runs/<task>/predictability_<x>.json that predictability.py --out wrote by hand (experiments.py plans
    none): the ratios per head, its seeds side by side, and the command that rebuilds the file."""
    md = []
    for fname in sorted(os.listdir(os.path.join(runs, task))):
        if not (fname.startswith("predictability_") and fname.endswith(".json")):
            continue
        pj = read_json(os.path.join(runs, task, fname))
        if not pj:  # a damaged file has no command to show
            md.append(f"`{fname}` is unreadable: rerun the predictability.py command that wrote it.\n")
            continue
        if not jobs.predictability_current(pj, runs, task, [os.path.join(runs, task, os.path.basename(f))
                                                           for f in pj["rollouts"]]):
            md.append(f"`{fname}` is stale (the demos or an eval it read changed): rerun its command.\n")
            continue
        by_stem = collections.defaultdict(list)                 # h16_ptp_hideprop -> [(success, ratios), ...]
        for f, r in pj["rollouts"].items():
            name, res = rollout_eval(runs, task, f)
            by_stem[re.sub(r"_s\d+_\d+$", "", name)].append((res["success_rate"] if res else float("nan"), r["ratio"]))
        rows = [[stem, ", ".join(f"{sr:.2f}" for sr, _ in v)] +
                [", ".join(f"{r[str(k)]:.2f}" for _, r in v) + f" (mean {np.mean([r[str(k)] for _, r in v]):.2f})"
                 for k in pj["windows"]] for stem, v in by_stem.items()]
        flags = {"--windows": ",".join(map(str, pj["windows"])), "--steps": pj["steps"], "--folds": pj["folds"],
                 "--seed": pj["seed"], "--episodes": pj.get("episodes", "all")}
        defaults = predictability.Config()
        extra = "".join(f" {k} {v}" for k, v in flags.items() if str(v) != str(getattr(defaults, k[2:])))
        which = {"success": ", successful episodes only, as the expert's demos are",
                 "fail": ", failed episodes only"}.get(pj.get("episodes"), "")
        md.append(f"Head seeds side by side, ratios{which} (`python predictability.py --task {task} --rollouts "
                  f"{','.join(pj['rollouts'])}{extra} --out {runs}/{task}/{fname}`, by hand):\n")
        md.append(table(["head", "success, per seed"] + [f"ratio K={k}, per seed" for k in pj["windows"]], rows) + "\n")
    return md


def history_section(doc) -> list:
    """Section 3: success of the PTP heads against their history length."""
    md, series, rows = ["\n## 3. History length (paper Fig. 6): PTP heads, B = 1, chunk 8\n"], {}, []
    for task in TASKS:
        pts = [(h, doc.R.rate(task=task, exp="history", name=f"h{h}_ptp_s0", samples=1, chunk=8))
               for h in (2, 4, 8, 16)]
        series[TASK_TITLE[task]] = pts
        rows.append([TASK_TITLE[task]] + ["—" if y is None else f"{y:.2f}" for _, y in pts])
    md.append(table(["task", "h2", "h4", "h8", "h16"], rows))
    plots.lines(doc.fig("history"), "Success vs history length (PTP)", series, "history To (frames)", log_x=True)
    md.append("\n![history](fig_history.png)\n")
    return md


def verify_settings() -> list:
    """[(label, head name, chunk, sampler name, budgets B)]: jobs.VERIFY_SETTINGS as the report names them."""
    return [(f"{label}, {infer.sampler_name(*sm).upper()}" if chunk == 1 else label, name, chunk,
             infer.sampler_name(*sm), budgets) for label, name, chunk, sm, budgets in VERIFY_SETTINGS]


def verification_section(doc) -> list:
    """Section 4: B candidates, PTP pick vs random pick, per task and pooled over the tasks."""
    closed_sampler, default_sampler = (infer.sampler_name(*sm) for sm in (CLOSED_LOOP_SAMPLER, DEFAULT_SAMPLER))
    md = [f"\n## 4. Verification budget (paper Fig. 7): B candidates, PTP pick vs random pick\n\nThree settings "
          f"where a pick can matter: the h16 PTP head run closed loop (chunk 1, sampled with "
          f"{closed_sampler.upper()}: the default sampler, {default_sampler.upper()}, costs 10x as many denoiser "
          f"passes a query, too many for a 2-core CPU at chunk 1 and B = 10); the same head trained with "
          f"`--no-obs-mask` (our variant: each past token also reads the frames after its time), in the same "
          f"closed loop; and an under-trained head ({UNDER_TRAINED_STEPS} steps instead of "
          f"{doc.cfg.head_steps}) at chunk 8 with the default sampler. B = 1 is plain sampling. The closed-loop "
          f"heads take head seeds 1, 2 with `--only verify --seeds 3`: a cell with ± is the mean ± std over the "
          f"seeds its row names, and every pair stays within a seed.\n"]
    pooled = {(s[0], c): {} for s in verify_settings() for c in VERIFY_COMPARISONS}  # -> {which B: pairs}
    for task in TASKS:
        lines, pairs = verification_task(doc, task)
        md += lines
        for key, groups in pooled.items():
            for g, p in pairs[key].items():
                groups.setdefault(g, []).extend(p)
    md.append("Each setting, all tasks pooled (this treats the same held-out seeds at several B as independent "
              "episodes, which they are not quite: read it as a summary, not an exact test):\n\n"
              + "".join(f"- {setting}: {c}: {groups_line(groups)}\n" for (setting, c), groups in pooled.items()))
    return md + bench_lines(doc.cfg.runs, "verify")


def verification_task(doc, task):
    """One task's verification table, pairs, outcomes and figure -> (markdown lines, {(setting, comparison): pairs}).
    A closed-loop setting's head seeds (VERIFY_SEEDED) pool: a cell is the mean over the seeds that exist, pairs
    stay within a seed, and the episodes of every seed count in the outcomes."""
    rows, series, outcomes, pairs, lines = [], {}, {}, {}, []
    picked = {}  # head name -> {seed: its PTP pick at each B}: the mask's own comparison, at the same seed and B
    for setting, name, chunk, sampler, budgets in verify_settings():
        seeds = range(REPORT_SEEDS if name in VERIFY_SEEDED else 1)
        got = {s: {sel: [doc.R.get(task=task, exp="verify", name=seeded(name, s), chunk=chunk, samples=b,
                                   sampler=sampler, select="ptp" if b == 1 else sel) for b in budgets]
                   for sel in ("ptp", "random")} for s in seeds}
        picked[name] = {s: g["ptp"] for s, g in got.items()}
        for g in got.values():  # each seed's pairs, pooled group by group
            for c, groups in verify_pairs(g, budgets).items():
                for which, ps in groups.items():
                    pairs.setdefault((setting, c), {}).setdefault(which, []).extend(ps)
        lines += [f"- {setting}: {c}: {groups_line(pairs[setting, c])}\n" for c in VERIFY_COMPARISONS]
        outcomes[f"{setting}, B=1"] = [g["ptp"][0] for g in got.values()]  # which failures a pick removes
        outcomes.update({f"{setting}, {sel} pick, {budgets_label(budgets[1:])}": [r for g in got.values()
                                                                                  for r in g[sel][1:]]
                         for sel in ("ptp", "random")})
        n = max(sum(g["ptp"][0] is not None for g in got.values()), 1)
        for sel in ("ptp", "random"):
            rates = {b: [g[sel][i]["success_rate"] for g in got.values() if g[sel][i]] for i, b in enumerate(budgets)}
            series[f"{setting}, {sel}"] = [(b, float(np.mean(r)) if r else None) for b, r in rates.items()]
            rows.append([setting if n == 1 else f"{setting} ({n} seeds)", sel] + [
                "" if b not in rates else rate_cell(rates[b]) for b in SAMPLES])
    masked, unmasked = picked["h16_ptp_s0"], picked["h16_ptp_nomask_s0"]
    both = [pair for s in masked if s in unmasked for pair in zip(masked[s], unmasked[s])]
    lines.append(f"- the observation mask against none, PTP pick, every B, seed by seed: {paired_line(both)}\n")
    md = [f"**{TASK_TITLE[task]}**\n", table(["setting", "pick"] + [f"B={b}" for b in SAMPLES], rows) + "\n",
          "Paired by seed:\n\n" + "".join(lines)]
    if any(r for rs in outcomes.values() for r in rs):
        md.append("\nHow the episodes ended, each pick's B > 1 pooled (does a pick remove the memory failures, "
                  "WRONG ..., or the manipulation ones?):\n\n" + outcome_table(outcomes, first="setting") + "\n")
    if any(y is not None for pts in series.values() for _, y in pts):
        plots.lines(doc.fig(f"verify_{task}"), f"Verification budget: {TASK_TITLE[task]}", series, "samples B")
        md.append(f"![verify {task}](fig_verify_{task}.png)\n")
    return md, pairs


def seeded(name, seed) -> str:
    """h16_ptp_s0 -> h16_ptp_s<seed>: the same head at another training seed."""
    return name[:-len("_s0")] + f"_s{seed}" if seed else name


def rate_cell(rates) -> str:
    """The success rates of one cell's head seeds -> '0.82', or their mean ± std: '0.81 ± 0.07'."""
    if not rates:
        return "—"
    return f"{rates[0]:.2f}" if len(rates) == 1 else f"{np.mean(rates):.2f} ± {np.std(rates):.2f}"


def caching_section(doc) -> list:
    """Section 5: success against training wall clock, cached heads against uncached ones."""
    R = doc.R
    md = ["\n## 5. Caching (paper Fig. 8): success vs training wall-clock, cached vs uncached\n\n"
          "Minutes are each run's own wall clock: a run that shared the cores with other jobs shows a lower "
          "steps/s, and its minutes overstate the recipe's cost. The figure therefore puts each run at its steps "
          "divided by the FASTEST steps/s its recipe reached on this task: the minutes the run needs "
          "uncontended. The uncached recipe runs the frozen stage-1 encoder on the raw frames of every batch "
          "(`head.py --no-cache`), as the public code's `--emb True --cached False` does.\n"]
    for task in TASKS:
        rows, done = [], {"cached": [], "uncached (--no-cache)": []}  # recipe -> [(steps, steps/s, eval)]
        for steps, name, recipe in ([(s, f"h16_ptp_s0_{s}steps", "cached") for s in CACHED_STEPS] +
                                    [(doc.cfg.head_steps, "h16_ptp_s0", "cached")] +
                                    [(s, f"h16_ptp_s0_nocache_{s}steps", "uncached (--no-cache)") for s in UNCACHED_STEPS]):
            e = R.find(task=task, exp="caching", name=name)
            res = R.get(task=task, exp="caching", name=name)
            sec = R.head_seconds(e["head_key"]) if e else None
            rate = "—" if sec is None else f"{steps / sec:.1f}"
            rows.append([recipe, steps, "—" if sec is None else f"{sec / 60:.1f}", rate, cell(res)])
            if sec is not None and res:
                done[recipe].append((steps, steps / sec, res))
        md.append(f"**{TASK_TITLE[task]}**\n")
        md.append(table(["recipe", "steps", "training minutes", "steps/s", "success"], rows) + "\n")
        md.append("".join(caching_lines(done["cached"], done["uncached (--no-cache)"])))
        if any(done.values()):  # x: a run's steps at its recipe's fastest steps/s here, its minutes uncontended
            series = {r: [(n / fastest(pts) / 60, res["success_rate"]) for n, _, res in pts]
                      for r, pts in done.items()}
            top = max(x for pts in series.values() for x, _ in pts)
            plots.lines(doc.fig(f"caching_{task}"), f"Caching: {TASK_TITLE[task]}", series,
                        "training minutes at the recipe's uncontended speed", ticks=range(0, math.ceil(top) + 1, 2))
            md.append(f"![caching {task}](fig_caching_{task}.png)\n")
    return md + bench_lines(doc.cfg.runs, "caching")


def caching_lines(cached, uncached) -> list:
    """[(steps, steps/s, eval)] of each recipe -> the speed-up of its fastest runs; both recipes at the same
    steps; and at the same uncontended minutes: the longest uncached run against the longest cached run that
    needs no more time. Pairs are by seed."""
    if not cached or not uncached:
        return []
    fast_c, fast_u = fastest(cached), fastest(uncached)
    md = [f"- Speed: cached {fast_c:.2f} steps/s, uncached {fast_u:.2f}, fastest runs: the cache trains "
          f"{fast_c / fast_u:.1f}x as many steps a minute (the paper: over 5x).\n"]
    same = {n: res for n, _, res in cached}
    for n, _, res_u in uncached:  # the same network and steps, only fed otherwise: caching changes a step's cost
        if n in same:
            md.append(f"- The same steps: {n} cached steps score {same[n]['success_rate']:.2f}, {n} uncached "
                      f"{res_u['success_rate']:.2f} (cached against uncached: {paired_line([(same[n], res_u)])}).\n")
    n_u, _, res_u = max(uncached, key=lambda p: p[0])
    minutes = n_u / fast_u / 60
    within = [p for p in cached if p[0] / fast_c / 60 <= minutes]
    if within:
        n_c, _, res_c = max(within, key=lambda p: p[0])
        md.append(f"- The same minutes: in the {minutes:.1f} min that {n_u} uncached steps take, the cached recipe "
                  f"trains {n_c} steps and scores {res_c['success_rate']:.2f} against {res_u['success_rate']:.2f} "
                  f"(cached against uncached: {paired_line([(res_c, res_u)])}).\n")
    return md


def fastest(runs) -> float:
    """[(steps, steps/s, eval)] -> the highest steps/s: the run that shared the cores least."""
    return max(v for _, v, _ in runs)


def bench_lines(runs, tag) -> list:
    """The rows of `python -m repro.bench`'s table with this tag, as its last run wrote them to runs/bench.json:
    the variants timed alternately in one process, so their ratio holds even on a busy machine."""
    rep = read_json(os.path.join(runs, "bench.json")) or {}
    rows = [r[1:] for r in rep.get("table", []) if r[0] == tag]
    if not rows:
        return [f"\nSide by side: — (`python -m repro.bench` writes {runs}/bench.json)\n"]
    m, quick = rep["machine"], rep["config"].get("quick")
    return [f"\nSide by side, the variants alternating in one run (`python -m repro.bench{' --quick' * bool(quick)}`, "
            f"finished {rep.get('finished', 'at a time not recorded')}, {m['threads']} torch threads on {m['cores']} "
            f"cores, load {m['load_at_start']:.2f} at its start{'; --quick: rough numbers' * bool(quick)}):\n",
            table(["measurement", "median", "comparison / target"], rows) + "\n"]


def ablations_section(doc) -> list:
    """Section 6: the paper's App. A, one column per ablation, each question answered by a paired test."""
    R, runs = doc.R, doc.cfg.runs
    closed_sampler = infer.sampler_name(*CLOSED_LOOP_SAMPLER)
    md = ["\n## 6. Ablations (paper App. A)\n\nEncoder- vs decoder-PTP (A.1): encoder-PTP = the stage-1 "
          "encoder trained with PTP, head without; decoder-PTP = encoder trained WITHOUT PTP "
          f"(`encoder.py --no-ptp`, in {runs}/{ABLATION_RUNS}/), head with PTP. Chunk 1 vs 8 (A.2), and the "
          "2-frame head in closed loop (the paper's short-context short-chunk policy). "
          "Past actions as inputs (A.3, `head.py --past-actions`): every past observation token also "
          "carries the action executed at its time, with and without PTP. Head seeds 1, 2 (`--only ablations "
          "--seeds 3`) of the past-action pair and of the full PTP and encoder-PTP columns, at chunk 8 the main "
          "table's heads; the other columns are seed 0's. B = 1 and "
          f"{infer.sampler_name(*DEFAULT_SAMPLER).upper()} sampling throughout.\n"]
    abl = os.path.join(runs, ABLATION_RUNS)
    rows, paired, outcomes = [], [], []
    for task in TASKS:  # each column: [its eval at head seed 0, 1, ...], None where the plan or the artefact has none
        got = {c: [R.get(task=task, exp="ablations", samples=1, runs=abl if own_encoder else runs,
                         **{**kw, "name": seeded(kw["name"], s)})
                   for s in range(REPORT_SEEDS)] for c, kw, own_encoder in ABLATION_COLUMNS}
        rows.append([TASK_TITLE[task]] + [seeds_cell(got[c]) for c, _, _ in ABLATION_COLUMNS])
        a3 = {c: got[c] for c in A3_COLUMNS}
        if any(any(v) for v in list(a3.values())[2:]):  # A.3 was run: how its episodes ended, beside the plain pair
            outcomes.append(f"How the episodes of A.3's heads and the plain pair ended, {TASK_TITLE[task]}, every "
                            f"head seed pooled:\n\n{outcome_table(a3, first='head')}\n")
        # two evals of other sections on the same episodes: section 4's closed loop (B = 1, CLOSED_LOOP_SAMPLER)
        # and the main table's no-history head (chunk 8)
        got[f"PTP chunk 1, {closed_sampler.upper()}"] = [R.get(task=task, exp="verify", name="h16_ptp_s0", chunk=1,
                                                              samples=1, select="ptp", sampler=closed_sampler)]
        got["2 frames chunk 8"] = [R.get(task=task, exp="main", name="h2_ptp_s0", chunk=8, samples=1)]
        borrowed = ((f"PTP chunk 1, {closed_sampler.upper()}", "PTP chunk 1", "section 4's closed-loop sampler against "
                     "the default one"), ("2 frames chunk 1", "2 frames chunk 8", "A.2: closed loop, no history"))
        paired += [f"- {TASK_TITLE[task]}, {a} against {b} ({why}): {paired_line(list(zip(got[a], got[b])))}"
                   for a, b, why in ABLATION_PAIRS + borrowed]  # seed with seed
    md.append(table(["task"] + [c for c, _, _ in ABLATION_COLUMNS], rows))
    md.append("\nPaired by held-out seed (a against b: the episodes only one of the two solves decide a sign test):\n")
    noptp_pa = dict((c, kw) for c, kw, _ in ABLATION_COLUMNS)[A3_COLUMNS[-1]]
    given = [line for task in TASKS for line in past_given_lines(
        doc, task, [seeded(noptp_pa["name"], s) for s in range(REPORT_SEEDS)], "ablations")]
    return md + paired + [""] + outcomes + past_actions_mechanism(doc) + given


def past_actions_mechanism(doc) -> list:
    """A.3's heads beside the plain pair, on the mechanism's held-out windows: does the chunk copy the past actions?"""
    keys = MECHANISM_KEYS + ("chunk_mse_past_actions_swapped",)
    names = {c: kw["name"] for c, kw, _ in ABLATION_COLUMNS}  # head seed 0's
    rows = [[TASK_TITLE[task], names[c]] + mechanism_cells(doc, task, names[c], keys=keys) for task in TASKS
            for c in A3_COLUMNS]
    rows = [r for r in rows if set(r[2:]) != {"—"}]
    return ["The mechanism of the past-action heads beside the plain pair (`python -m repro.mechanism --task T`, as in "
            "its section above); `chunk, actions swapped`: the executed chunk's error with each window's past actions "
            "in the observation tokens replaced by another window's, at the same noise draws (against `chunk`: how "
            "much the chunk copies them):\n",
            table(["task", "head"] + MECHANISM_COLUMNS + ["chunk, actions swapped"], rows) if rows else "—", ""]


DIAGNOSTIC_PAIRS = (  # which head loses more to a shuffle, and does a shuffled head still beat no history?
    (("PTP h16", "shuffled"), ("no-PTP h16", "shuffled")), (("PTP h16", "intact"), ("PTP h16", "shuffled")),
    (("no-PTP h16", "intact"), ("no-PTP h16", "shuffled")),
    (("PTP h16", "shuffled"), ("no-history", "")), (("no-PTP h16", "shuffled"), ("no-history", "")))


def diagnostic_section(doc) -> list:
    """Section 7: the h16 heads with their history intact, shuffled or truncated, beside the no-history head."""
    md = ["\n## 7. Does the policy use its history? (ours)\n\nThe h16 heads evaluated with their past frames "
          "shuffled, or truncated to the last two (`infer.py --corrupt-history`), beside the no-history "
          "head. A policy that relies on its memory should fall towards the no-history level; it can fall below it, "
          "since both corruptions leave the training distribution (a truncated history looks like an episode's "
          "first steps at every step).\n"]
    rows, groups, paired = [], {}, []
    modes = (("none", "intact"), ("shuffle", "shuffled"), ("truncate", "truncated"))
    for task in TASKS:
        row, groups[TASK_TITLE[task]], got = [TASK_TITLE[task]], {}, {}
        for name, label in (("h16_ptp_s0", "PTP h16"), ("h16_noptp_s0", "no-PTP h16")):
            for mode, how in modes:
                got[label, how] = v = doc.R.get(task=task, exp="diagnostic", name=name, corrupt=mode, samples=1,
                                                chunk=8)
                row.append(cell(v))
                groups[TASK_TITLE[task]][f"{label} {how}"] = v["success_rate"] if v else None
        got["no-history", ""] = v = doc.R.get(task=task, exp="diagnostic", name="h2_ptp_s0", samples=1, chunk=8)
        rows.append(row + [cell(v)])
        groups[TASK_TITLE[task]]["no-history h2"] = v["success_rate"] if v else None
        paired += [f"- {TASK_TITLE[task]}, {' '.join(a)} against {' '.join(b).strip()}: "
                   f"{paired_line([(got[a], got[b])])}" for a, b in DIAGNOSTIC_PAIRS]  # paired by seed
    md.append(table(["task"] + [f"{label} {how}" for label in ("PTP h16", "no-PTP h16") for _, how in modes]
                    + ["no-history (h2)"], rows))
    md.append("\nPaired by held-out seed (the episodes only one of the two solves decide a sign test):\n")
    md += paired
    plots.bars(doc.fig("diagnostic"), "History diagnostic (B=1, chunk 8)", groups)
    md.append("\n![diagnostic](fig_diagnostic.png)\n")
    return md + hidden_proprio_lines(doc)


def hidden_proprio_lines(doc) -> list:
    """Section 7, second part: the h16 heads trained with `--hide-past-proprio`, against each other and against
    their intact twins (the main table's heads), every head seed that exists. The past proprio states where the
    cube or nut started outright; without it the memory must come from the frames' embeddings."""
    md = ["\nThe same two heads trained with `head.py --hide-past-proprio` (a diagnostic): every past observation "
          "token has its proprio zeroed, in training and at test time, so the memory must come from the frames. "
          "B = 1, chunk 8; head seeds 1 and 2 come from `--seeds 3` (the intact ones from the main table's).\n"]
    hid = "past proprio hidden"
    kinds = [(kind, how, exp, suffix) for kind in ("ptp", "noptp")
             for how, exp, suffix in (("intact", "main", ""), (hid, "diagnostic", "_hideprop"))]
    name = lambda kind, suffix, s: f"h16_{kind}{suffix}_s{s}"
    label = lambda kind, how: f"{'PTP' if kind == 'ptp' else 'no-PTP'}, {how}"
    rows, paired, outcomes, mech = [], [], {}, []
    for task in TASKS:
        got = {(kind, how): [doc.R.get(task=task, exp=exp, name=name(kind, suffix, s), samples=1, chunk=8)
                             for s in range(doc.cfg.seeds)] for kind, how, exp, suffix in kinds}
        if not any(got["ptp", hid] + got["noptp", hid]):
            continue
        rows.append([TASK_TITLE[task]] + [seeds_cell(v) for v in got.values()])
        paired += [f"- {TASK_TITLE[task]}, {text}, seed by seed: {paired_line(zip(got[a], got[b]))}\n"
                   for text, a, b in ((f"PTP against no-PTP, {hid}", ("ptp", hid), ("noptp", hid)),
                                      ("PTP, intact against hidden", ("ptp", "intact"), ("ptp", hid)),
                                      ("no-PTP, intact against hidden", ("noptp", "intact"), ("noptp", hid)))]
        outcomes[task] = {label(*k): v for k, v in got.items()}
        mech += [[TASK_TITLE[task], label(kind, how), s] + mechanism_cells(doc, task, name(kind, suffix, s))
                 for s in range(doc.cfg.seeds) if got["ptp", hid][s] or got["noptp", hid][s]
                 for kind, how, _, suffix in kinds]  # the seeds whose hidden pair was run
    mech = [row for row in mech if set(row[3:]) != {"—"}]  # a head not measured (or not trained) has no row
    if not rows:
        return md + ["\n— (`python -m repro.experiments --only diagnostic`)\n"]
    md.append(table(["task"] + [label(k, h).replace(",", "") for k, h, _, _ in kinds], rows))
    md.append("\nPaired by held-out seed, each head seed's two heads:\n\n" + "".join(paired))
    md += [f"\nHow the episodes ended, {TASK_TITLE[task]}, every head seed pooled:\n\n"
           + outcome_table(o, first="head") + "\n" for task, o in outcomes.items()]
    md.append("\nThe mechanism of these heads (`python -m repro.mechanism --task T`, as in its section above):\n\n"
              + (table(["task", "head", "seed"] + MECHANISM_COLUMNS, mech) if mech else "—") + "\n")
    given = [line for task in outcomes for line in past_given_lines(
        doc, task, [name("noptp", "_hideprop", s) for s in range(doc.cfg.seeds)], "diagnostic")]
    return md + ["\n" + line for line in given]


def budget_section(doc) -> list:
    """Section 8: the diffusion rows of the main table at each training budget of jobs.BUDGETS."""
    recipes = budget_recipes(doc.cfg.head_steps)  # [(lr, steps)]: the main table's first
    show = lambda r: f"lr {r[0]:g} x {r[1]} steps"
    md = [f"\n## 8. Training budget (ours): the diffusion rows at {', '.join(map(show, recipes))}\n\n"
          f"Every diffusion row of the main table ({show(recipes[0])}) trained again with other budgets, the "
          f"cosine schedule stretched or shrunk to the new length; the baselines get the same budget as PTP. "
          f"Does a lower lr get as far with more steps, and does a baseline overtake PTP with more training? "
          f"Minutes are each run's own wall clock, the mean over its seeds: a run that shared the cores with "
          f"another job shows more.\n"]
    for task in BUDGET_TASKS:
        md += budget_task(doc, task, recipes, show)
    return md


def budget_task(doc, task, recipes, show) -> list:
    """One task's budget table and its paired comparisons: each recipe against the main one, PTP against the
    baselines at each other recipe, and the other recipes against one another."""
    R, cfg, rows, got = doc.R, doc.cfg, [], {}
    main_r, others = recipes[0], recipes[1:]
    for label, kw in MAIN[:3]:  # the paper's diffusion rows
        for r in recipes:
            evals, secs = [], []
            for s in range(cfg.seeds):
                name = budget_name(task, kw, s, *r, cfg.head_steps)
                e, res = R.find(task=task, exp="budget", name=name), R.get(task=task, exp="budget", name=name)
                sec = R.head_seconds(e["head_key"]) if e else None
                evals.append(res)
                secs += [sec] if sec is not None and res else []
            got[label, r] = evals
            rows.append([label, f"{r[0]:g}", r[1], f"{np.mean(secs) / 60:.1f}" if secs else "—", seeds_cell(evals)])
    md = [f"**{TASK_TITLE[task]}**\n",
          table(["method", "lr", "head steps", "training minutes", "success"], rows) + "\n"]
    pairs = [(row, r, row, main_r) for r in others for row in ("Diffusion PTP", "Diffusion no-PTP")]
    pairs += [("Diffusion PTP", r, b, r) for r in others for b in ("Diffusion no-PTP", "Diffusion no-history")]
    pairs += [("Diffusion PTP", r, "Diffusion PTP", q) for i, r in enumerate(others) for q in others[i + 1:]]
    for a, ra, b, rb in pairs:
        md.append(f"- {a} at {show(ra)} against {b} at {show(rb)}, seed by seed: "
                  f"{paired_line(zip(got[a, ra], got[b, rb]))}")
    return md + [""]


def scale_section(doc) -> list:
    """Section 9: the PTP / no-PTP pair at each setting of jobs.scale_settings (a larger decoder on the paper's
    demo count, nuisance features, dropout in the head or in the encoder) beside the main table's pair, with each head's mechanism."""
    md = [f"\n## 9. Nearer the paper's setting (ours): decoder size, demo count, a richer observation, "
          f"dropout\n\nThe paper's code trains a width-256, 8-layer decoder (9M parameters) on 50 LH ALOHA demos "
          f"(100 for LH Square) for about 10^5 steps, on observations far richer than ours; the main table's "
          f"decoder is width {head.Config.width} x {head.Config.layers} layers on {data.DataConfig.episodes} demos. "
          f"Here the PTP / no-PTP pair is trained again (`python -m repro.experiments --only scale`): at width "
          f"{SCALE_DECODER['width']} x {SCALE_DECODER['layers']} layers on the paper's demo count (`head.py "
          f"--episodes N` keeps the first N demos; the encoder and the cache stay the task's); at the default size "
          f"with {SCALE_NUISANCE} nuisance features per frame (`--nuisance`: a smooth random signal of each "
          f"episode's seed, which says nothing about the task); where the paper's demo count is not ours, at the "
          f"default size on it; and at the default size with the dropout of the paper's code ({SCALE_DROPOUT:g} in "
          f"every decoder layer, `--dropout`; the paper's text names none), once in the head and once in the stage-1 "
          f"policy alone (`encoder.py --dropout {SCALE_DROPOUT:g}`, an encoder and cache of its own in "
          f"{doc.cfg.runs}/{ENCODER_DROPOUT_RUNS}/, and a default head). The same recipe, the same 50 held-out "
          f"episodes, B = 1, chunk 8. If a no-PTP head leaned more on what its past slots hold in training "
          f"(`reliance`), its train/test gap would cost it more. Training minutes are each head's wall time beside "
          f"another job, at loads that differ from job to job, so they do not rank the settings' step costs; the "
          f"bench times those side by side (`python -m repro.bench --quick --levers dropout`).\n"]
    main_label = (f"width {head.Config.width}, {head.Config.layers} layers, {data.DataConfig.episodes} demos "
                  f"(the default)")
    for task in BUDGET_TASKS:
        settings = [(main_label, {}, "main", "")] + [(label, kw, "scale", f) for label, kw, f in scale_settings(task)]
        rows, got, given = [], {}, []
        for label, kw, exp, folder in settings:
            runs = os.path.join(doc.cfg.runs, folder) if folder else doc.cfg.runs  # the encoder its heads sit on
            for c, kind in ((-1, "PTP"), (0, "no-PTP")):
                names = [plan_name(doc.plan, task, {"history": 16, "past_tokens": c, **kw}, s)
                         for s in range(doc.cfg.seeds)]
                if c == 0 and exp == "scale":  # each no-PTP seed's --past-given evaluation, where it was run
                    given += past_given_lines(doc, task, names, exp, runs)
                got[label, kind] = evals = [doc.R.get(task=task, exp=exp, name=n, samples=1, chunk=8, runs=runs)
                                            for n in names]
                path = head_file(runs, task, names[0])
                ck = jobs.load_checkpoint(path) if evals[0] else None
                size = f"{sum(v.numel() for v in ck['model'].values()) / 1e6:.2f}M" if ck else "—"
                minutes = f"{ck['train_seconds'] / 60:.0f}" if ck and ck.get("train_seconds") else "—"
                rows.append([label, kind, size, minutes, seeds_cell(evals)]
                            + mechanism_cells(doc, task, names[0], runs))
        if not any(v for (label, _), evals in got.items() if label != main_label for v in evals):
            md.append(f"**{TASK_TITLE[task]}**: — (`python -m repro.experiments --only scale --task {task}`)\n")
            continue
        md += [f"**{TASK_TITLE[task]}** (size, training minutes and mechanism: head seed 0; `python -m "
               f"repro.mechanism --task {task} --heads NAME`):\n",
               table(["setting", "head", "parameters", "training minutes", "success"] + MECHANISM_COLUMNS, rows) + "\n"]
        md += [f"- {label}, PTP against no-PTP, seed by seed: "
               f"{paired_line(zip(got[label, 'PTP'], got[label, 'no-PTP']))}" for label, *_ in settings]
        md += [f"- {kind}, {label} against the default's, seed by seed: "
               f"{paired_line(zip(got[label, kind], got[main_label, kind]))}"
               for label, *_ in settings[1:] for kind in ("PTP", "no-PTP")]
        md += ["\n" + "\n".join(given)] if given else []
        md.append("\nHow the episodes ended, every head seed pooled:\n\n"
                  + outcome_table({f"{label}, {kind}": evals for (label, kind), evals in got.items()}, first="head")
                  + "\n")
    return md


SECTIONS = (  # (the experiment that makes it, its writer, how its heading starts), in the document's order
    ("main", main_table, "## 1. "), ("main", variant_section, "## 1b. "), ("main", mechanism_section, "## The mechanism"),
    ("predictability", predictability_section, "## 2. "), ("history", history_section, "## 3. "),
    ("verify", verification_section, "## 4. "), ("caching", caching_section, "## 5. "),
    ("ablations", ablations_section, "## 6. "), ("diagnostic", diagnostic_section, "## 7. "),
    ("budget", budget_section, "## 8. "), ("scale", scale_section, "## 9. "))


def wall_times(doc, ledger, only=None, old="") -> list:
    """The job time each experiment took per task, from the ledger, and each run of experiments.py. With only
    (report --only), the rows of the other experiments and the runs listed in the old section stay as they are:
    another machine's ledger made them."""
    kept = {cells[0]: cells for line in old.splitlines() if re.match(r"\| \w+ \|", line)  # experiment -> cells
            for cells in [[c.strip() for c in line.strip().strip("|").split("|")]]}
    md = ["\n## Wall time of each experiment\n\nSummed from `experiments.json` (each job's own wall time; "
          "jobs ran `parallel_jobs` at a time, so the elapsed time of a run is shorter than the sum). A model "
          "trained by hand, outside experiments.py, counts with the training time in its checkpoint; "
          "evaluations made that way are counted as 'not timed'.\n"]
    rows = []
    for exp in EXPERIMENTS:
        if only is not None and exp not in only and exp in kept:  # not measured again: kept as it stands
            rows.append(kept[exp])
            continue
        row = [exp]
        for task in TASKS + VARIANT_TASKS:
            sec, done, untimed = experiment_time(doc.R, ledger, exp, task)
            extra = f" (+{untimed} job{'s' * (untimed > 1)} not timed)" if untimed else ""
            row.append(f"{sec / 60:.1f} min{extra}" if done else "—")
        rows.append(row)
    md.append(table(["experiment"] + [TASK_TITLE[t] for t in TASKS + VARIANT_TASKS], rows))
    listed = [line for line in old.splitlines() if line.startswith("- `python -m repro.experiments")]
    for s in ledger.get("invocations", []):  # this ledger's runs, after those the old section lists
        line = (f"- `python -m repro.experiments {' '.join(s['argv'])}`: {s['wall_seconds'] / 60:.1f} min, "
                f"{s['jobs_run']} jobs, {s['parallel_jobs']} side by side, finished {s['finished']}"
                + (f", FAILED: {', '.join(s['failed'])}" if s["failed"] else ""))
        listed += [] if line in listed else [line]
    if listed:
        md += ["\nRuns of `python -m repro.experiments` (elapsed wall time):\n"] + listed
    return md


def plan_name(plan, task, kw, seed):
    """The head name the plan gave a row (head_args keywords, history included) at this seed."""
    return head_args(task, steps=plan.cfg.head_steps, seed=seed, **kw)[1]


# ----------------------------------------------------------------------------------------------
# python -m repro.report: results.md from what exists; --pairs A:B,...: paired comparisons of any evaluations

PAIRS_EXAMPLE = "runs/square/eval_h16_ptp_s0_1.json:runs/square/eval_h2_ptp_s0_1.json"


@dataclass
class Config:
    """Write docs/results.md and its figures from the current artefacts (the plan's flags must be the ones the
    experiments ran with); or, with --pairs, compare evaluations of the same held-out seeds episode by episode
    (A against B): success counts, discordant episodes and the sign test, each pair and pooled."""
    runs: str = field(default="runs", metadata={"help": "root folder of all artefacts (read only)"})
    docs: str = field(default="", metadata={"help": "folder of results.md and its figures (default: the "
                                                    "repository's docs/)"})
    seeds: int = field(default=REPORT_SEEDS, metadata={"help": "head seeds shown in the main table"})
    episodes: int = field(default=jobs.Config.episodes, metadata={"help": "held-out episodes per evaluation"})
    gifs: int = field(default=jobs.Config.gifs, metadata={"help": "GIFs per evaluation (only the commands shown)"})
    head_steps: int = field(default=jobs.Config.head_steps, metadata={"help": "optimiser steps of every "
                                                                              "full-length head"})
    head_batch: int = field(default=jobs.Config.head_batch, metadata={"help": "samples per step of every head"})
    encoder_steps: int = field(default=jobs.Config.encoder_steps, metadata={"help": "optimiser steps of every "
                                                                                    "encoder"})
    only: str = field(default="", metadata={"help": f"comma-separated experiments ({', '.join(EXPERIMENTS)}) "
                                                    f"whose sections to rewrite in the existing results.md, "
                                                    f"keeping the others as they stand (empty: "
                                                    f"the whole document)"})
    pairs: str = field(default="", metadata={"help": f"comma-separated A:B pairs of infer.py eval JSONs to "
                                                     f"compare instead, e.g. {PAIRS_EXAMPLE}"})


def main(cfg: Config):
    if cfg.pairs:
        return compare(cfg)
    plan_cfg = jobs.Config(runs=canonical_runs(cfg.runs), docs=cfg.docs, seeds=cfg.seeds, episodes=cfg.episodes,
                           gifs=cfg.gifs, head_steps=cfg.head_steps, head_batch=cfg.head_batch,
                           encoder_steps=cfg.encoder_steps)
    check_plan_flags(plan_cfg)
    only = jobs.parse_list(cfg.only, EXPERIMENTS, "--only") if cfg.only else []
    check_docs_writable(plan_cfg)
    path = rewrite_sections(plan_cfg, only) if only else write_all(plan_cfg)
    print(f"report -> {os.path.relpath(path)}")
    return path


def load_eval(path):
    if not os.path.isfile(path):
        raise cli.UserError(f"--pairs: {path} not found; infer.py writes runs/<task>/eval_<head>_<B>.json")
    res = read_json(path)
    if not isinstance(res, dict) or not isinstance(res.get("episodes"), list) or "success_rate" not in res:
        raise cli.UserError(f"--pairs: {path} is not an evaluation JSON of infer.py (no episodes in it)")
    return res


def compare(cfg: Config) -> list:
    """-> one line per pair, then the pooled line (also printed)."""
    items = [p for p in cfg.pairs.split(",") if p.strip()]
    if not items or any(p.count(":") != 1 for p in items):
        raise cli.UserError(f"--pairs must be comma-separated A.json:B.json pairs, e.g. --pairs {PAIRS_EXAMPLE}")
    pairs, lines = [], []
    for item in items:
        a_path, b_path = (p.strip() for p in item.split(":"))
        a, b = load_eval(a_path), load_eval(b_path)
        try:
            w, l = discordant(a, b)
        except ValueError as e:
            raise cli.UserError(f"--pairs {a_path}:{b_path}: {e}")
        n, ka, kb = len(a["episodes"]), sum(e["success"] for e in a["episodes"]), sum(e["success"] for e in b["episodes"])
        lines.append(f"{a_path} {ka}/{n} against {b_path} {kb}/{n}: discordant episodes {w}:{l}, "
                     f"sign test p = {sign_test(w, l):.3f}")
        pairs.append((a, b))
    lines.append("pooled: " + paired_line(pairs))
    print("\n".join(lines))
    return lines


if __name__ == "__main__":
    sys.argv[0] = "python -m repro.report"  # argparse names the command in --help as it is typed
    cli.run_main(main, cli.parse_config(Config))
