"""The records (repro/records.py): which records count for a plan's jobs, and when a record goes stale."""
import json
import os
from dataclasses import dataclass, replace
from types import SimpleNamespace

import head
import infer
from repro import records


@dataclass
class _Want:  # a stand-in job configuration: one field that changes the outcome, one that does not
    steps: int = 4000
    lr: float = 3e-3
    log_every: int = 100


def _plan(tmp_path, eval_want=None):
    """encoder -> cache (no record) -> head -> eval, as jobs.Plan chains them."""
    runs = str(tmp_path / "runs")
    job = lambda kind, out, want, deps: SimpleNamespace(kind=kind, output=out and os.path.join(runs, out),
                                                        want=want, deps=deps, command=f"python {kind}")
    jobs = {"enc": job("encoder", "t/encoder.pt", _Want(), []),
            "cache": job("cache", "", None, ["enc"]),
            "head": job("head", "t/head_h.pt", _Want(), ["cache"]),
            "eval": job("eval", "t/eval_h_1.json", eval_want or infer.Config(samples=1), ["head"])}
    return SimpleNamespace(jobs=jobs, cfg=SimpleNamespace(runs=runs))


def _write(root, rel, kind, config, inputs, outcome):
    os.makedirs(os.path.dirname(os.path.join(root, rel)), exist_ok=True)
    with open(os.path.join(root, rel), "w") as fh:
        json.dump({"kind": kind, "config": config, "inputs": inputs, "outcome": outcome}, fh)


def _chain(root, head_steps=4000, eval_head_hash="H", head_encoder_hash="E"):
    _write(root, "t/encoder.json", "encoder", {"steps": 4000, "lr": 3e-3}, {}, {"file_hash": "E"})
    _write(root, "t/head_h.json", "head", {"steps": head_steps, "lr": 3e-3, "log_every": 7},
           {"encoder_hash": head_encoder_hash}, {"file_hash": "H"})
    _write(root, "t/eval_h_1.json", "eval", {"samples": 1, "method": "ddpm"}, {"head_hash": eval_head_hash},
           {"rollouts_hash": "R", "head_config": {"regression": False}, "episodes": []})


def test_a_chain_of_current_records_counts(tmp_path):
    root = str(tmp_path / "records")
    _chain(root)
    store = records.Store(_plan(tmp_path), root)
    assert store.get("eval")["inputs"]["head_hash"] == "H"
    assert store.get("head") and store.get("enc") and not store.stale


def test_a_record_of_another_recipe_is_stale_and_so_is_everything_downstream(tmp_path):
    root = str(tmp_path / "records")
    _chain(root, head_steps=1000)  # trained at another --steps than today's recipe
    store = records.Store(_plan(tmp_path), root)
    assert store.get("eval") is None and store.get("head") is None and store.get("enc") is not None
    assert "recipe" in store.stale["t/head_h.json"] and "input" in store.stale["t/eval_h_1.json"]


def test_bookkeeping_fields_and_new_flags_keep_a_record(tmp_path):
    """log_every changes nothing trained; a flag the record predates counts as its default."""
    root = str(tmp_path / "records")
    _chain(root)
    plan = _plan(tmp_path)
    plan.jobs["head"].want = replace(_Want(), log_every=1)
    assert records.Store(plan, root).get("eval") is not None


def test_hashes_link_each_record_to_its_inputs_records(tmp_path):
    root = str(tmp_path / "records")
    _chain(root, eval_head_hash="OTHER")  # an eval of another head file than the recorded one
    store = records.Store(_plan(tmp_path), root)
    assert store.get("head") is not None and store.get("eval") is None
    _chain(root, head_encoder_hash="OTHER")  # a head trained on another encoder
    assert records.Store(_plan(tmp_path), root).get("head") is None


def test_a_rebuilt_checkpoint_with_the_same_weights_keeps_its_downstream_records(tmp_path):
    """A checkpoint stores its own training seconds, so a bit-identical rebuild (a fresh clone has no runs/) is a
    new file: its record names it as a rebuild, and heads on either file count. Other weights replace the record."""
    import torch
    plan, root = _plan(tmp_path), str(tmp_path / "records")
    out = plan.jobs["enc"].output
    os.makedirs(os.path.dirname(out))

    def train(seconds, w=1.0):  # the checkpoint an encoder run writes, as far as the record reads it
        torch.save({"config": {"steps": 4000, "lr": 3e-3}, "demos_hash": "D", "train_seconds": seconds,
                    "curve": [(100, 0.5, seconds)], "model": {"w": torch.full((3,), w)}}, out)
        records.record_job(plan, "enc", root)
        return records.read_json(os.path.join(root, "t/encoder.json"))

    first = train(10.0)
    old_hash = first["outcome"]["file_hash"]
    _write(root, "t/head_h.json", "head", {"steps": 4000, "lr": 3e-3}, {"encoder_hash": old_hash}, {"file_hash": "H"})
    rebuilt = train(11.0)
    assert rebuilt["outcome"] == first["outcome"] and rebuilt["rebuilds"][0]["same_by"] == "weights hash"
    new_hash = rebuilt["rebuilds"][0]["file_hash"]
    assert new_hash != old_hash and records.Store(plan, root).get("head") is not None
    _write(root, "t/head_h.json", "head", {"steps": 4000, "lr": 3e-3}, {"encoder_hash": new_hash}, {"file_hash": "H"})
    assert records.Store(plan, root).get("head") is not None  # a head trained on the rebuild counts too
    assert train(11.0) == rebuilt  # the same file again: the record is unchanged
    # a record from before weights were hashed: the same final loss stands for the same weights
    del rebuilt["outcome"]["weights_hash"], rebuilt["rebuilds"]
    records.write(root, "t/encoder.json", rebuilt)
    assert train(12.0)["rebuilds"][0]["same_by"] == "final loss and loss curve"
    other = train(13.0, w=2.0)  # other weights: a new encoder, and the head on the old one is stale
    assert "rebuilds" not in other and records.Store(plan, root).get("head") is None
    # a head rebuilt on a rebuilt encoder names the rebuild and its cache, whose bytes name it: the same inputs
    head_old = {"kind": "head", "config": {"steps": 4000, "lr": 3e-3}, "inputs": {"encoder_hash": "E", "cache_hash": "C"},
                "outcome": {"final_loss": 0.1, "curve": [[100, 0.1]], "file_hash": "H", "weights_hash": "W"}}
    head_new = {**head_old, "inputs": {"encoder_hash": "E2", "cache_hash": "C2"}}
    assert records.same_weights(plan.jobs["head"], head_old, head_new, {"E2": "E"}) == "weights hash"
    assert records.same_weights(plan.jobs["head"], head_old, head_new, {}) is None  # E2: another encoder


def test_an_eval_counts_only_for_its_own_flags_and_sampler(tmp_path):
    root = str(tmp_path / "records")
    _chain(root)
    assert records.Store(_plan(tmp_path, infer.Config(samples=5)), root).get("eval") is None
    assert records.Store(_plan(tmp_path, infer.Config(samples=1, method="ddim")), root).get("eval") is None
    # DDPM ignores --denoise-steps, so a record does not go stale when that flag changes
    assert records.Store(_plan(tmp_path, infer.Config(samples=1, denoise_steps=3)), root).get("eval") is not None


def test_record_relpath_mirrors_the_runs_tree():
    assert records.record_relpath("runs", "runs/lh_aloha/head_h16_ptp_s0.pt") == "lh_aloha/head_h16_ptp_s0.json"
    assert records.record_relpath("runs", "runs/x/lh_aloha/eval_a_1.json") == "x/lh_aloha/eval_a_1.json"


def test_records_are_written_sorted_and_atomically(tmp_path):
    root = str(tmp_path)
    a = records.write(root, "t/x.json", {"b": 1, "a": [1, 2]})
    first = open(a, "rb").read()
    records.write(root, "t/x.json", {"a": [1, 2], "b": 1})
    assert open(a, "rb").read() == first and first.endswith(b"\n")
    assert records.load_all(root) == {"t/x.json": {"a": [1, 2], "b": 1}}
    assert not [f for f in os.listdir(os.path.join(root, "t")) if f.startswith(".tmp")]


def test_head_config_fields_all_have_defaults_a_record_can_fall_back_on():
    """same_config falls back on a field's default for a record that predates it: every field needs one."""
    got = {"steps": head.Config.steps}
    assert records.same_config(got, head.Config())


def test_results_md_is_what_the_committed_records_render(tmp_path):
    """docs/results.md is generated: `python -m repro.report` on the committed records gives it byte for byte
    (figures aside), on any checkout, with or without runs/."""
    from repro import report
    out = report.main(report.Config(docs=str(tmp_path)))
    committed = open(os.path.join(records.ROOT, "docs", "results.md")).read()
    assert open(out).read() == committed, "docs/results.md is stale: run `python -m repro.report` and commit it"


def test_an_evaluation_by_hand_keeps_its_command():
    """An evaluation run without --head (infer.py's default head, as the quickstart runs it) is recorded with a
    command that runs it again: no empty --head, and it parses back to the same Config."""
    import cli
    from repro.jobs import eval_args
    cfg = infer.Config(task="lh_aloha", samples=5)
    argv = eval_args(cfg)
    assert "--head" not in argv and "" not in argv
    assert cli.parse_config(infer.Config, argv[1:]) == cfg
    assert eval_args(replace(cfg, head="runs/x/head_a.pt"))[3:5] == ["--head", "runs/x/head_a.pt"]


def test_the_bench_s_record_is_its_own_run_and_stays_as_written(tmp_path):
    """runs/bench.json -> docs/records/bench.json with the command and finish time the bench wrote; converting
    again leaves the record as it is (it named its conversion's time once, so every conversion rewrote it)."""
    runs, recs = tmp_path / "runs", str(tmp_path / "records")
    runs.mkdir()
    bench = {"config": {"peer_reps": 36}, "command": "python -m repro.bench --peer-reps 36", "seconds": 760.0,
             "finished": "2026-12-22 14:38", "table": []}
    (runs / "bench.json").write_text(json.dumps(bench))
    plan = SimpleNamespace(jobs={}, evals=[], cfg=SimpleNamespace(runs=str(runs)))
    assert records.convert(plan, recs, "abc1234") == [os.path.join(recs, "bench.json")]
    rec = json.load(open(os.path.join(recs, "bench.json")))
    assert (rec["meta"]["command"], rec["meta"]["finished"], rec["meta"]["commit"]) == (
        bench["command"], "2026-12-22 14:38", "abc1234") and rec["outcome"] == bench
    assert records.convert(plan, recs, "abc1234") == []


def test_the_report_names_each_rebuild_with_its_kernels():
    from repro import render
    rebuilt = {"rebuilds": [{"meta": {"cpu": "EPYC", "cpu_kernels": "AVX2"}, "same_by": "weights hash"}]}
    doc = SimpleNamespace(R=SimpleNamespace(store=SimpleNamespace(all={"t/encoder.json": rebuilt, "t/head.json": {}})))
    assert render.rebuilds_line(doc) == " Rebuilt with the weights on record: `t/encoder.json` (EPYC, AVX2, the same weights hash)."
    assert render.rebuilds_line(SimpleNamespace(R=SimpleNamespace(store=SimpleNamespace(all={})))) == ""
