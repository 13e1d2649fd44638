"""The shared renderer of docs/results.md: look-ups into the plan's records, cells, paired tests, tables, and
the document around the experiments' sections (header, wall times, every command).

Each number is read from a record (repro/records.py) that counts for its job: today's recipe, hash-linked to
its inputs' records. Anything missing or stale is shown as "—", each section names the records it rests on
and the stale ones with their commands, so the report never mixes old and new runs, and never reads runs/.
Each experiment's sections live in its module (repro/exp_<name>.py, SECTIONS); sections() puts them in the
document's order and write() builds the document one section at a time. python -m repro.report is its
command line; python -m repro.experiments calls write_all() after its jobs.
"""
from __future__ import annotations

import collections
import glob
import math
import os
from dataclasses import dataclass, replace

import numpy as np
import cli
import infer
from repro import jobs, records
from repro.jobs import REPORT_SEEDS, TASKS, VARIANT_TASKS, build_plan

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))  # the repository: docs/ lives there

TASK_TITLE = {"lh_aloha": "LH ALOHA", "lh_square": "LH Square", "square": "Square", "lh_aloha_region": "LH ALOHA region"}


class Results:
    """Look-ups into the records of the plan's jobs: only a record of today's recipe, hash-linked to its inputs'
    records, counts (records.Store). `used` collects the records a section read, so the section can name them."""

    def __init__(self, plan, store=None):
        self.plan, self.store, self.used = plan, store or records.Store(plan, jobs.records_dir(plan.cfg)), []

    def record(self, key):
        """The job's counting record (None: missing or stale), noted as used."""
        rec = self.store.get(key) if key in self.plan.jobs else None
        if rec is not None:
            self.used.append(self.store.relpath(key))
        return rec

    def current(self, key):
        return self.record(key) is not None

    def find(self, **want):
        # unless asked for: the eval that executes as planned, on --episodes held-out seeds
        want = {"action_noise": 0.0, "episodes": self.plan.cfg.episodes, **want}
        for e in self.plan.evals:
            if all(e[k] == v for k, v in want.items()):
                return e
        return None

    def get(self, **want):
        """-> the eval's outcome (its JSON, with "_stem", "_command") or None when missing or stale. Its head must
        be current too: an eval of a head trained at another --head-steps or --head-batch does not count."""
        e = self.find(**want)
        rec = self.record(e["key"]) if e else None
        return rec and {**rec["outcome"], "_stem": e["stem"], "_command": self.plan.jobs[e["key"]].command}

    def rate(self, **want):
        res = self.get(**want)
        return None if res is None else res["success_rate"]

    def head_seconds(self, head_key):
        rec = self.record(head_key)
        return rec and rec["outcome"].get("train_seconds")

    def extra(self, runs, task, fname, head_name):
        """A record outside the plan (a mechanism entry, an eval made by hand) of runs/<task>/<fname>, counted only
        if it names the current record of the plan's head `head_name` as its input."""
        key = f"{runs}/{task} head {head_name}"
        if key not in self.plan.jobs:
            return None
        rel = records.record_relpath(self.plan.cfg.runs, os.path.join(runs, task, fname))
        rec = self.store.extra(rel, key)
        if rec is not None:
            self.used.append(rel)
        return rec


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


def outcome_table(evals, first="policy"):
    """{policy: [eval JSON or None, ...]} -> how their episodes ended, every eval pooled: one column per
    outcome (envs.py's Env.outcome, recorded by infer.py), success first, then the commonest."""
    counts = {k: collections.Counter(e.get("outcome", "not recorded") for r in rs if r for e in r["episodes"])
              for k, rs in evals.items()}
    total = sum(counts.values(), collections.Counter())
    kinds = sorted(total, key=lambda k: (k != "success", -total[k], k))
    rows = [[label, sum(c.values())] + [c[k] or "" for k in kinds] for label, c in counts.items() if c]
    return table([first, "episodes"] + kinds, rows) if rows else "—"


def gif_links(res):
    """The first success and failure GIF an evaluation wrote, as markdown links relative to results.md (the GIFs
    stay under runs/, which git ignores: the links open in the checkout that ran the evaluation)."""
    if res is None:
        return ""
    out = []
    stem = os.path.basename(res["_stem"])
    for kind in ("success", "fail"):
        for i in range(8):
            gif = f"{stem}_ep{i}_{kind}.gif"
            if gif in res.get("gifs", ()):  # written under runs/ by the run that the record describes
                path = os.path.join(ROOT, os.path.dirname(res["_stem"]), gif)  # from docs/, wherever --docs is:
                out.append(f"[{kind}]({os.path.relpath(path, os.path.join(ROOT, 'docs'))})")  # the same bytes
                break
    return " ".join(out)


def table(header, rows):
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    return "\n".join(lines + ["| " + " | ".join(str(c) for c in r) + " |" for r in rows])


def seeded(name, seed) -> str:
    """h16_ptp_s0 -> h16_ptp_s<seed>: the same head at another training seed."""
    return name[:-len("_s0")] + f"_s{seed}" if seed else name


MECHANISM_COLUMNS = ["past", "random past", "chunk", "chunk, past given", "reliance"]


MECHANISM_KEYS = ("past_mse", "random_past_mse", "chunk_mse", "chunk_mse_past_given", "reliance")


def mechanism_cells(doc, task, name, runs=None, keys=MECHANISM_KEYS) -> list:
    """A head's mechanism record (python -m repro.mechanism) as cells of its keys (MECHANISM_COLUMNS' by default);
    dashes unless it was measured on the head that the current head record describes."""
    rec = doc.R.extra(runs or doc.cfg.runs, task, f"mechanism_{name}.json", name)
    if rec is None:
        return ["—"] * len(keys)
    r, fmt = rec["outcome"], lambda v: "—" if v is None else f"{v:.4f}"
    return [fmt(r[k]) if k in r else "—" for k in keys]


def past_given_lines(doc, task, names, exp="main", runs=None) -> list:
    """No-PTP heads evaluated with `infer.py --past-given` against their plain evaluations, where run: one line
    per head, and the heads pooled when there are several. Success that comes back when the past slots get the
    executed actions is the train/test gap's."""
    runs, lines, pairs = runs or doc.cfg.runs, [], []
    for name in names:
        plain = doc.R.get(task=task, exp=exp, name=name, runs=runs)
        rec = doc.R.extra(runs, task, f"eval_{name}_1_pastgiven.json", name)
        if not (rec and plain):
            continue
        given = rec["outcome"]
        lines.append(f"`{name}` with its past slots given the executed actions (`{rec['meta']['command']}`): "
                     f"{cell(given)}, against {cell(plain)} without; given against plain, "
                     f"{paired_line([(given, plain)])}.\n")
        pairs.append((given, plain))
    if len(pairs) > 1:
        lines.append(f"{TASK_TITLE[task]}, these {len(pairs)} heads pooled, given against plain: "
                     f"{paired_line(pairs)}.\n")
    return lines


def bench_lines(R, tag) -> list:
    """The rows of `python -m repro.bench`'s table with this tag, from its record (bench.json): the variants timed
    alternately in one process, so their ratio holds even on a busy machine."""
    rec = R.store.all.get("bench.json")
    rep = rec["outcome"] if rec else {}
    rows = [r[1:] for r in rep.get("table", []) if r[0] == tag]
    if not rows:
        return ["\nSide by side: — (`python -m repro.bench`, then `python -m repro.records`)\n"]
    R.used.append("bench.json")
    m, quick = rep["machine"], rep["config"].get("quick")
    command = rep.get("command") or f"python -m repro.bench{' --quick' * bool(quick)}"
    return [f"\nSide by side, the variants alternating in one run (`{command}`, "
            f"finished {rep.get('finished', 'at a time not recorded')} on {rec['meta']['cpu']}, {m['threads']} torch "
            f"threads on {m['cores']} cores, load {m['load_at_start']:.2f} at its start"
            f"{'; --quick: rough numbers' * bool(quick)}):\n",
            table(["measurement", "median", "comparison / target"], rows) + "\n"]


def experiment_time(R, exp, task):
    """Minutes of this experiment's own jobs on this task that have a counting record: each record's seconds
    (the job's wall time under experiments.py, else the training time its model recorded). -> (seconds, done,
    untimed)."""
    total, done, untimed = 0.0, 0, 0
    for k, job in R.plan.jobs.items():
        rec = R.store.get(k) if job.experiment == exp and f"/{task} " in k else None
        if rec is None:
            continue
        done += 1
        if rec["meta"].get("seconds") is not None:
            total += rec["meta"]["seconds"]
        else:
            untimed += 1
    return total, done, untimed


@dataclass
class Doc:
    """What every section reads: the plan's current records and where the document and its figures go."""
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


def sections() -> list:
    """[(experiment, writer, how its heading starts)] of every experiment module's SECTIONS, in the document's
    order (each section's place: 1, 1.1, ..., 9)."""
    got = [(place, exp.NAME, writer, heading) for exp in jobs.modules() for place, heading, writer in exp.SECTIONS]
    return [(name, writer, heading) for _, name, writer, heading in sorted(got, key=lambda s: s[0])]


def write_all(cfg) -> str:
    """The report of every experiment and task, at least the paper's REPORT_SEEDS head seeds (what is missing
    says so), from the records -> the path of results.md."""
    return write(cfg, full_plan(cfg))


def full_plan(cfg):
    """Every experiment's jobs on every task, at least REPORT_SEEDS head seeds: what the report can show."""
    return build_plan(replace(cfg, seeds=max(cfg.seeds, REPORT_SEEDS), family="", rows=""), jobs.EXPERIMENTS,
                      TASKS + VARIANT_TASKS)


def write(cfg, plan) -> str:
    """Write results.md and its figures into docs_dir(cfg), one section after another, from the records alone
    (a pure function of them: the same records give the same bytes) -> the file's path."""
    doc = Doc(Results(plan), plan, docs_dir(cfg))
    md = header(doc)
    for exp, section, _ in sections():
        md += section_with_records(doc, exp, section)
    md += wall_times(doc) + every_command(plan)
    path = os.path.join(doc.out, "results.md")
    text = "\n".join(md)
    cli.atomic_write_bytes(path, text.encode())
    for fig in glob.glob(os.path.join(doc.out, "fig_*.png")):  # a figure of records no longer shown goes too
        if f"]({os.path.basename(fig)})" not in text:
            os.remove(fig)
    return path


def section_with_records(doc, exp, section) -> list:
    """One section, followed by the records it rests on and the stale ones it passed over. A section that no
    record bears shows its heading and the command that makes its records, not a table of dashes."""
    R, stale_before = doc.R, set(doc.R.store.stale)
    R.used = []
    md = section(doc)
    used = list(dict.fromkeys(R.used))
    stale = [rel for rel in doc.R.store.stale if rel not in stale_before]
    heading = next((line for line in "\n".join(md).splitlines() if line.startswith("## ")), None)
    if heading is None:  # a part of another section, with nothing to show
        return md
    if not used and "Not re-run yet" in "".join(md):  # the section says so itself, with its own command
        pass
    elif not used:  # the mechanism is measured by hand on the main table's heads, not planned
        cmd = ("`python -m repro.mechanism --task T`, then `python -m repro.records`" if "mechanism" in heading
               else f"`python -m repro.experiments --only {exp}` (`--dry-run` lists its jobs)")
        md = [f"\n{heading}\n\nNot re-run yet at the current recipe: {cmd}.\n"]
    else:
        md.append(f"Records ({len(used)}, under `{records_label(doc)}`): {records_list(used)}.\n")
    if stale:
        md.append("Stale records, not shown (rerun their commands): " + "; ".join(
            f"`{rel}` ({R.store.stale[rel]}: `{R.store.all[rel]['meta']['command']}`)" for rel in stale) + ".\n")
    return md


def records_list(used) -> str:
    """lh_aloha/eval_a.json, lh_aloha/head_a.json, ... -> '`lh_aloha/`: eval_a, head_a; ...': every record named,
    folder by folder."""
    by_dir = collections.defaultdict(list)
    for rel in used:
        by_dir[os.path.dirname(rel)].append(os.path.splitext(os.path.basename(rel))[0])
    return "; ".join(f"`{d}/`: {', '.join(names)}" if d else ", ".join(names) for d, names in by_dir.items())


def records_label(doc) -> str:
    return os.path.relpath(jobs.records_dir(doc.cfg), ROOT) + "/"


def every_command(plan) -> list:
    return ["\n## Every command\n\n```\n" + "\n".join(j.command for j in plan.jobs.values()) + "\n```\n"]


def header(doc) -> list:
    cfg, store = doc.cfg, doc.R.store
    newest = max((r.get("meta", {}).get("finished", "") for r in store.all.values()), default="")
    return [f"# Results\n\nGenerated by `python -m repro.report` from the {len(store.all)} records under "
            f"`{records_label(doc)}`" + (f" (the newest finished {newest})" if newest else "") + ". Every number "
            f"below is read from a record whose configuration is today's recipe for its job and whose inputs are "
            f"the files its upstream records describe; each section names its records, and the stale ones it "
            f"passed over. `—` means no such record yet (`python -m repro.experiments --dry-run` lists what is "
            f"missing). Success rates are over {cfg.episodes} held-out episodes, seeds 1,000,000 + i, the SAME "
            f"seeds for every policy of a task (paired); CI = 95% Wilson interval. {encoders_line(doc)}"
            f"{rebuilds_line(doc)}\n"]


def encoders_line(doc) -> str:
    """Which encoder each task's heads sit on (its hash, and the torch threads that trained it): two runs of
    the same command at other thread counts give other encoders, and the heads' results move with them."""
    got = []
    for task in TASKS + VARIANT_TASKS:
        rec = doc.R.store.get(f"{doc.cfg.runs}/{task} encoder")
        if rec:
            n, cpu = rec["outcome"].get("torch_threads"), rec["meta"]["cpu"]
            threads = f"{n} torch thread{'s' * (n != 1)}" if n else "threads not recorded"
            got.append(f"{task} `{rec['outcome']['file_hash']}` ({threads}, {cpu})")
    return f"Encoders (file hash): {', '.join(got)}." if got else "No encoder recorded yet."


def rebuilds_line(doc) -> str:
    """The checkpoints rebuilt with their record's weights (records.with_rebuild): where, on which kernels, and
    how the weights were shown the same. A record that names rebuilds stands for those files too."""
    got = [f"`{rel}` ({r['meta'].get('cpu')}, {r['meta'].get('cpu_kernels') or 'kernels not recorded'}, the same "
           f"{r['same_by']})" for rel, rec in sorted(doc.R.store.all.items()) for r in rec.get("rebuilds", [])]
    return f" Rebuilt with the weights on record: {', '.join(got)}." if got else ""


def wall_times(doc) -> list:
    """The job time each experiment took per task, from its records, and each run of experiments.py."""
    md = ["\n## Wall time of each experiment\n\nSummed from the records (each job's own wall time; jobs ran "
          "side by side, so the elapsed time of a run is shorter than the sum). A model trained by hand, outside "
          "experiments.py, counts with the training time it recorded; evaluations made that way are counted as "
          "'not timed'.\n"]
    rows = []
    for exp in jobs.EXPERIMENTS:
        row = [exp]
        for task in TASKS + VARIANT_TASKS:
            sec, done, untimed = experiment_time(doc.R, exp, task)
            extra = f" (+{untimed} job{'s' * (untimed > 1)} not timed)" if untimed else ""
            row.append(f"{sec / 60:.1f} min{extra}" if done else "—")
        rows.append(row)
    md.append(table(["experiment"] + [TASK_TITLE[t] for t in TASKS + VARIANT_TASKS], rows))
    runs = (doc.R.store.all.get("invocations.json") or {}).get("runs", [])
    listed = [f"- `python -m repro.experiments {' '.join(s['argv'])}`: {s['wall_seconds'] / 60:.1f} min, "
              f"{s['jobs_run']} jobs, {s['parallel_jobs']} side by side, finished {s['finished']}"
              + (f" on {s['cpu']}" if s.get("cpu") else "")
              + (f", FAILED: {', '.join(s['failed'])}" if s["failed"] else "") for s in runs]
    if listed:
        md += ["\nRuns of `python -m repro.experiments` (elapsed wall time):\n"] + listed
    return md


def verify_gain_lines(doc, tasks, folders=("",)) -> list:
    """What verification can pick among B candidates on the mechanism's held-out windows, for every head measured
    under --runs/<folder>/<task>/ of each folder (folder "": the main table's heads)."""
    rows = []
    for folder, task in ((f, t) for f in folders for t in tasks):
        runs = os.path.join(doc.cfg.runs, folder) if folder else doc.cfg.runs
        prefix = os.path.join(folder, task, "mechanism_")
        names = sorted(rel[len(prefix):-len(".json")] for rel in doc.R.store.all if rel.startswith(prefix))
        for name in names:
            rec = doc.R.extra(runs, task, f"mechanism_{name}.json", name)
            if rec and "verify" in rec["outcome"]:
                v = rec["outcome"]["verify"]
                rows.append([TASK_TITLE[task], name, v["samples"]] + [f"{v[k]:.4f}" for k in (
                    "chunk_mse_picked", "chunk_mse_random", "chunk_mse_best")] + [captured_cell(v)] + [
                    f"{v['score_chunk_r']:+.2f}"] + [f"{v[k]:+.2f}" if k in v else "—" for k in ("score_chunk_rank_r",)]
                    + [f"{v['past_err_spread']:.4f}" if "past_err_spread" in v else "—"])
    if not rows:
        return []
    return ["\nWhat verification can pick, on the same windows: B candidates each, and the executed chunk's error "
            "of the candidate whose past tokens best match the true past (`picked`), of a random candidate "
            "(`random`, the mean) and of the best one (`best`, an oracle); `r` is how well the verification score "
            "ranks the candidates' chunks (Pearson, per window, averaged; 0: not at all), `rank r` the same on ranks "
            "(Spearman); `captured` is the share of the headroom (random minus best) the pick removes, with a 95% "
            "bootstrap interval over the windows; `past spread` how far the candidates' past errors differ (their "
            "std per window, averaged). A `—`: its record predates that column (`python -m repro.mechanism`).\n",
            table(["task", "head", "B", "picked", "random", "best", "captured", "r", "rank r", "past spread"], rows)
            + "\n"]


def captured_cell(v) -> str:
    """The headroom's share the pick takes: from the record's interval when it has one, else from its means."""
    if "captured" in v:
        share, lo, hi = v["captured"]
        return f"{share:+.0%} ({lo:+.0%} to {hi:+.0%})"
    room = v["chunk_mse_random"] - v["chunk_mse_best"]
    return f"{(v['chunk_mse_random'] - v['chunk_mse_picked']) / room:+.0%}" if room > 0 else "—"
