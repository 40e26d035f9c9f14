"""``glissando reproduce``: the plan covers the paper's ablations, runs are resumable and skipped
when finished, records survive, tables and claim verdicts are computed from the records."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

from _synth_fixture import TINY_DATA, tiny_data_root, tiny_overrides
from glissando import cli
from glissando.errors import UserError
from glissando.reproduce import benchmark, runner, tables
from glissando.train.config import model_config_from

tiny_data = pytest.fixture(scope="module")(tiny_data_root)


# --------------------------------------------------------------------------------------------------
# The plan


def test_plan_holds_every_variant_of_the_paper_with_three_seeds_where_claims_need_them():
    runs = benchmark.plan()
    ids = [r.run_id for r in runs]
    assert len(ids) == len(set(ids))
    names = {r.variant.name for r in runs}
    assert names == {
        "full",
        "net_star",
        "disen",
        "disde",
        "pose_image",
        "pose_joint",
        "no_pose",
        "latent_32",
        "latent_64",
        "latent_128",
        "latent_512",
        "chamfer",
        "paper_loss_weights",
        "kl_weak",
    }
    for name in ("full", "net_star", "disde"):
        assert {r.seed for r in runs if r.variant.name == name and "budget" not in r.run_id} == {
            0,
            1,
            2,
        }
    # Every variant's first seed comes before the budget curve and the extra seeds.
    assert ids.index("budget-full-s0") == len(benchmark.VARIANTS)
    assert [r.run_id for r in runs if r.baseline] == ["full-s0"]
    assert [r.run_id for r in runs if r.variant.occlusion and "budget" not in r.run_id] == [
        "full-s0",
        "full-s1",
        "full-s2",
    ]


def test_every_variant_config_loads_and_switches_what_its_row_says(tmp_path):
    switches = {
        "full": {},
        "net_star": {"point_encoder": False},
        "disen": {"encoder_transform": False},
        "disde": {"decoder_transform": False},
        "pose_image": {"pose_head": "image"},
        "pose_joint": {"pose_head": "joint"},
        "no_pose": {"pose_head": "none"},
        "latent_32": {"latent_dim": 32},
        "latent_64": {"latent_dim": 64},
        "latent_128": {"latent_dim": 128},
        "latent_512": {"latent_dim": 512},
        "chamfer": {},
        "paper_loss_weights": {},
        "kl_weak": {},
    }
    steps = set()
    for spec in benchmark.plan():
        config = runner.training_config(spec, tmp_path)
        model = model_config_from(config["model"])
        reference = model_config_from(
            runner.training_config(benchmark.plan()[0], tmp_path)["model"]
        )
        changed = {k: v for k, v in model.to_dict().items() if reference.to_dict()[k] != v}
        assert changed == switches[spec.variant.name], spec.run_id
        # The paper's setting: category-agnostic, point encoder on (except Glissando-Net*).
        assert model.num_categories == 0 and not model.category_input
        assert config["seed"] == spec.seed
        assert config["loss"]["shape"] == ("chamfer" if spec.variant.name == "chamfer" else "emd")
        if spec.variant.name == "paper_loss_weights":  # the paper's Eq. 1 weights
            paper = {"w_shape": 1.0, "w_kld": 100.0, "w_pose": 100.0, "w_scale": 10.0}
            assert {k: config["loss"][k] for k in paper} == paper
        if spec.variant.name == "kl_weak":  # shape:KL 1:1 instead of the base's 1:100
            assert config["loss"]["w_kld"] == config["loss"]["w_shape"] == 100.0
        if spec.run_id.startswith("budget-"):
            assert config["trainer"]["max_steps"] == max(benchmark.BUDGET.steps)
            assert config["trainer"]["save_at_steps"] == sorted(benchmark.BUDGET.steps)
        else:
            steps.add(config["trainer"]["max_steps"])
    assert len(steps) == 1, "every variant trains the same number of steps"
    assert reference.latent_dim == benchmark.BASE_LATENT


def test_only_selects_runs_and_names_the_valid_ones():
    assert [r.run_id for r in runner.select_runs(["full"])] == ["full-s0", "full-s1", "full-s2"]
    assert [r.run_id for r in runner.select_runs(["budget"])] == ["budget-full-s0"]
    assert [r.run_id for r in runner.select_runs(["disde-s1"])] == ["disde-s1"]
    with pytest.raises(UserError, match=r"unknown run 'fulll'.*full-s0"):
        runner.select_runs(["fulll"])


def test_save_at_steps_is_checked(tmp_path):
    from glissando.train import load_config

    with pytest.raises(UserError, match="trainer.save_at_steps must be a list of optimizer steps"):
        load_config(None, ["trainer.save_at_steps=[0, 5]"])
    with pytest.raises(UserError, match="trainer.save_at_steps"):
        load_config(None, ["trainer.save_at_steps=5"])


# --------------------------------------------------------------------------------------------------
# Locks


def test_a_run_held_by_a_live_process_is_busy_and_a_dead_owners_lock_is_taken(tmp_path):
    live = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(30)"])
    try:
        (tmp_path / runner.LOCK_NAME).write_text(str(live.pid))
        with pytest.raises(runner.RunBusy, match=str(live.pid)):
            with runner.RunLock(tmp_path):
                pass
    finally:
        live.kill()
        live.wait()
    # Now the owner is dead: the lock is taken over and removed on exit.
    with runner.RunLock(tmp_path):
        assert (tmp_path / runner.LOCK_NAME).read_text() == str(os.getpid())
    assert not (tmp_path / runner.LOCK_NAME).exists()


# --------------------------------------------------------------------------------------------------
# End to end at toy size


def _tiny_base(root):
    # The tiny network and two steps; the variants' own switches still apply on top.
    return [
        o
        for o in tiny_overrides(root, **{"trainer.max_steps": 2, "trainer.max_epochs": 1000})
        if not o.startswith(("loss.shape=", "data.val_split=", "model.point_encoder="))
    ] + ["data.val_split=null"]


@pytest.mark.slow
def test_reproduce_trains_evaluates_records_and_skips_finished_runs(
    tiny_data, tmp_path, monkeypatch, capsys
):
    monkeypatch.setattr(benchmark, "BUDGET", benchmark.Budget(steps=(1, 2)))
    out, results, doc = tmp_path / "runs", tmp_path / "records", tmp_path / "results.md"
    doc.write_text(f"# Results\n\nintro\n\n{tables.BEGIN}\nold\n{tables.END}\n\nafter\n")
    kwargs = dict(
        data=tiny_data,
        results=results,
        doc=doc,
        only=["full-s0", "net_star-s0", "budget"],
        base_overrides=_tiny_base(tiny_data),
        data_kwargs=TINY_DATA,
    )
    outcome = runner.run_reproduction(out, **kwargs)
    assert outcome == {
        "done": ["full-s0", "net_star-s0", "budget-full-s0"],
        "finished": [],
        "busy": [],
        "failed": [],
    }
    written = sorted(p.stem for p in results.glob("*.json"))
    assert written == [
        "baseline",
        "budget-full-s0-step000001",
        "budget-full-s0-step000002",
        "full-s0",
        "net_star-s0",
    ]
    full = json.loads((results / "full-s0.json").read_text())
    evaluated = json.loads((out / "full-s0" / "eval" / "full-s0" / "metrics.json").read_text())
    overall = evaluated["methods"]["Glissando-Net"]["overall"]
    assert full["test"]["overall"]["chamfer_x1000"] == pytest.approx(overall["chamfer_x1000"])
    assert full["steps"] == 2 and full["seed"] == 0 and full["variant"] == "full"
    assert set(full["occlusion"]) >= {"none", "top", "bottom", "left", "right", "centre"}
    assert full["command"].endswith("--only full-s0")
    assert full["machine"]["matmul_gflops_1024"] > 0
    star = json.loads((results / "net_star-s0.json").read_text())
    assert star["occlusion"] is None
    assert "model.point_encoder=false" in star["overrides"]
    # The budget points are the snapshots of one run, evaluated one by one.
    first = json.loads((results / "budget-full-s0-step000001.json").read_text())
    assert first["steps"] == 1 and first["train"]["total_steps"] == 2
    assert (out / "budget-full-s0" / "checkpoints" / "step_0000001.ckpt").is_file()
    baseline = json.loads((results / "baseline.json").read_text())
    base_eval = evaluated["methods"]["category mean (medoid shape, mean pose)"]["overall"]
    assert baseline["test"]["overall"]["chamfer_x1000"] == pytest.approx(base_eval["chamfer_x1000"])
    # The document's block is regenerated from the records; the rest is kept.
    text = doc.read_text()
    assert text.startswith("# Results\n\nintro\n\n") and text.endswith("after\n")
    assert "old" not in text
    full_rows = [
        [cell.strip() for cell in line.strip("|").split("|")]
        for line in text.splitlines()
        if line.startswith("| Glissando-Net (EMD) ")
    ]
    assert any(f"{full['test']['overall']['chamfer_x1000']:.2f}" in row for row in full_rows)
    assert "budget-full-s0-step000002" in text
    assert not list(out.rglob(runner.LOCK_NAME))

    # A rerun skips every finished run without touching it.
    capsys.readouterr()
    mtime = os.path.getmtime(out / "full-s0" / "checkpoints" / "last.ckpt")
    again = runner.run_reproduction(out, **kwargs)
    assert again["finished"] == ["full-s0", "net_star-s0", "budget-full-s0"] and not again["done"]
    assert os.path.getmtime(out / "full-s0" / "checkpoints" / "last.ckpt") == mtime

    # A lost record is written again from the trained run, without training it again.
    (results / "net_star-s0.json").unlink()
    ckpt = out / "net_star-s0" / "checkpoints" / "last.ckpt"
    mtime = os.path.getmtime(ckpt)
    third = runner.run_reproduction(out, **kwargs)
    assert third["done"] == ["net_star-s0"]
    assert os.path.getmtime(ckpt) == mtime
    assert json.loads((results / "net_star-s0.json").read_text())["test"] == star["test"]

    # A run folder trained with another config is never evaluated as this run.
    (results / "net_star-s0.json").unlink()
    changed = dict(kwargs, base_overrides=[*kwargs["base_overrides"], "optim.lr=0.002"])
    with pytest.raises(UserError, match=r"net_star-s0: trained with another config \(optim.lr"):
        runner.run_reproduction(out, **changed)


@pytest.mark.slow
def test_a_failing_run_is_counted_and_the_others_go_on(tiny_data, tmp_path, monkeypatch):
    real = runner.run_one

    def failing(spec, *args, **kwargs):
        if spec.run_id == "disen-s0":
            raise RuntimeError("boom")
        return real(spec, *args, **kwargs)

    monkeypatch.setattr(runner, "run_one", failing)
    outcome = runner.run_reproduction(
        tmp_path / "runs",
        data=tiny_data,
        results=tmp_path / "records",
        only=["disen-s0", "disde-s0"],
        base_overrides=_tiny_base(tiny_data),
        data_kwargs=TINY_DATA,
    )
    assert outcome["failed"] == ["disen-s0"] and outcome["done"] == ["disde-s0"]
    assert sorted(p.stem for p in (tmp_path / "records").glob("*.json")) == ["disde-s0"]


@pytest.mark.slow
def test_sigterm_stops_the_plan_after_the_run_in_progress(tiny_data, tmp_path, monkeypatch):
    import signal

    started = []

    def killed(spec, *args, **kwargs):
        started.append(spec.run_id)
        os.kill(os.getpid(), signal.SIGTERM)  # as a scheduler would; the run then fails
        raise RuntimeError("DataLoader worker killed")

    monkeypatch.setattr(runner, "run_one", killed)
    previous = signal.getsignal(signal.SIGTERM)
    with pytest.raises(KeyboardInterrupt):
        runner.run_reproduction(
            tmp_path / "runs",
            data=tiny_data,
            results=tmp_path / "records",
            only=["disen-s0", "disde-s0"],
            data_kwargs=TINY_DATA,
        )
    assert started == ["disen-s0"], "the next run must not start after a SIGTERM"
    assert signal.getsignal(signal.SIGTERM) == previous


def test_data_generated_with_other_arguments_is_refused(tmp_path):
    data = tmp_path / "data"
    data.mkdir()
    (data / ".demo-complete").write_text(json.dumps({"arguments": TINY_DATA, "seconds": 1}))
    with pytest.raises(UserError, match="other arguments than the benchmark's"):
        runner.run_reproduction(tmp_path / "runs", data=data, results=tmp_path / "r")


# --------------------------------------------------------------------------------------------------
# Tables and verdicts from hand-made records


def _record(variant, seed, chamfer, acc, occlusion=None, run=None):
    run = run or f"{variant}-s{seed}"
    return {
        "id": run,
        "run": run,
        "variant": variant,
        "seed": seed,
        "steps": 100,
        "command": f"glissando reproduce --only {run}",
        "test": {
            "overall": {"chamfer_x1000": chamfer, "acc_10deg10cm": acc},
            "per_category": {"mug": {"chamfer_x1000": chamfer, "count": 3}},
        },
        "occlusion": occlusion,
    }


def _occlusion(top):
    values = {"none": 1.0, "bottom": 1.5, "centre": 1.2, "left": 1.4, "right": 1.3, "top": top}
    rows = {k: {"chamfer_x1000": v, "acc_10deg10cm": 0.1} for k, v in values.items()}
    rows["average over occlusions"] = {"chamfer_x1000": 1.5, "acc_10deg10cm": 0.1}
    return rows


def _claims(text):
    rows = {}
    for line in text.split("#### Claims")[1].split("#### Runs")[0].splitlines():
        cells = [c.strip() for c in line.strip("|").split("|")]
        if len(cells) == 6 and cells[0] not in ("claim", "---"):
            rows[(cells[0], cells[1])] = cells
    return rows


def test_verdicts_follow_the_seed_spread():
    records = {}
    for seed, (c, a, top) in enumerate([(1.0, 0.20, 3.0), (1.2, 0.22, 3.2), (1.1, 0.24, 3.1)]):
        r = _record("full", seed, c, a, _occlusion(top))
        records[r["id"]] = r
    for seed, c in enumerate([2.0, 2.1, 2.2]):  # net_star: clearly worse shape, same pose
        r = _record("net_star", seed, c, 0.22 + 0.01 * seed)
        records[r["id"]] = r
    for r in (
        _record("chamfer", 0, 1.05, 0.10),  # shape within spread, pose clearly worse
        _record("latent_512", 0, 1.12, 0.2),  # "no change": holds
        _record("latent_32", 0, 0.5, 0.5),  # better than the full model: does not hold
    ):
        records[r["id"]] = r
    records["baseline"] = _record("baseline", None, 3.0, 0.05, run="full-s0") | {"id": "baseline"}
    text = tables.render(records)
    claims = _claims(text)
    shape, pose = "Chamfer x1000", "10deg10cm"
    assert claims[("the point encoder (training only) helps shape", shape)][-1] == "holds"
    assert claims[("the point encoder (training only) helps shape", shape)][3] == "+1.00"
    # Pose: 22.0% vs 23.0% with a spread of 4 points: within.
    cells = claims[("the point encoder (training only) helps pose", pose)]
    assert cells[-1] == "within seed spread" and cells[4] == "4.00 pts"
    assert claims[("EMD beats Chamfer as the shape loss (shape)", shape)][-1] == (
        "within seed spread"
    )
    assert claims[("EMD beats Chamfer as the shape loss (pose)", pose)][-1] == "holds"
    assert claims[("latent 256 beats latent 32 (shape)", shape)][-1] == "does not hold"
    assert claims[("beyond 256 the latent length changes little (shape)", shape)][-1] == (
        "holds (within seed spread)"
    )
    assert claims[("DisDe hurts shape more than DisEn", shape)][-1] == "not run yet"
    assert claims[("occlusion from the top hurts most (shape)", shape)][-1] == "holds"
    assert (
        claims[("the paper's network beats the category-mean baseline (shape)", shape)][-1]
        == "holds"
    )
    # Mean and standard deviation over the seeds.
    assert "1.10 ± 0.10 (n=3)" in text
    assert "22.0 ± 2.0% (n=3)" in text


def test_single_seed_rows_are_judged_against_the_largest_seed_spread():
    records = {}
    for seed, c in enumerate([1.0, 1.2, 1.1]):  # full: spread 0.2
        records[f"full-s{seed}"] = _record("full", seed, c, 0.2)
    for seed, c in enumerate([3.0, 4.0, 5.0]):  # disde: spread 2.0
        records[f"disde-s{seed}"] = _record("disde", seed, c, 0.2)
    records["disen-s0"] = _record("disen", 0, 1.5, 0.2)  # one seed, 0.4 worse than full
    cells = _claims(tables.render(records))[
        ("the encoder-side transform helps shape", "Chamfer x1000")
    ]
    # Against the full model's own spread (0.2) this would "hold"; DisDe's 2.0 says otherwise.
    assert cells[3] == "+0.40" and cells[4] == "2.00" and cells[-1] == "within seed spread"
    # Both rows with seeds: their own spreads (DisDe's), the same figure here.
    cells = _claims(tables.render(records))[
        ("the decoder-side transform helps shape", "Chamfer x1000")
    ]
    assert cells[4] == "2.00" and cells[-1] == "holds"


def test_the_budget_curves_longest_point_is_judged_against_the_baseline():
    records = {}
    for seed, c in enumerate([4.0, 4.2, 4.1]):  # full at the base length: spread 0.2
        records[f"full-s{seed}"] = _record("full", seed, c, 0.05)
    records["baseline"] = _record("baseline", None, 3.0, 0.05, run="full-s0") | {"id": "baseline"}
    longest = max(benchmark.BUDGET.steps)
    shape = f"the paper's network beats the baseline after {longest:,} steps (shape)"
    claims = _claims(tables.render(records))
    assert claims[(shape, "Chamfer x1000")][-1] == "not run yet"
    for steps, chamfer in [(longest // 2, 3.5), (longest, 2.5)]:
        point = _record("full", 0, chamfer, 0.3, run=benchmark.BUDGET.run_id)
        records[benchmark.BUDGET.point_id(steps)] = point | {"steps": steps, "train": {}}
    claims = _claims(tables.render(records))
    # The longest point (2.5), not the earlier one (3.5) or the 1,000-step runs (4.1).
    cells = claims[(shape, "Chamfer x1000")]
    assert cells[2] == "2.50 vs 3.00" and cells[3] == "+0.50" and cells[-1] == "holds"
    pose = claims[(shape.replace("(shape)", "(pose)"), "10deg10cm")]
    assert pose[3] == "+25.00 pts" and pose[-1] == "holds"
    assert (
        claims[("the paper's network beats the category-mean baseline (shape)", "Chamfer x1000")][
            -1
        ]
        == "does not hold"
    )


def test_verdict_without_any_seed_spread_says_so():
    records = {r["id"]: r for r in (_record("full", 0, 1.0, 0.2), _record("chamfer", 0, 2, 0.1))}
    claims = _claims(tables.render(records))
    assert claims[("EMD beats Chamfer as the shape loss (shape)", "Chamfer x1000")][-1] == (
        "no seed spread yet"
    )


def test_bad_records_and_documents_are_named(tmp_path):
    (tmp_path / "full-s0.json").write_text("{not json")
    with pytest.raises(UserError, match="full-s0.json: not a readable reproduction record"):
        tables.load_records(tmp_path)
    (tmp_path / "full-s0.json").write_text(json.dumps({"id": "other", "test": {}}))
    with pytest.raises(UserError, match="not a reproduction record"):
        tables.load_records(tmp_path)
    doc = tmp_path / "doc.md"
    doc.write_text("no markers")
    with pytest.raises(UserError, match="needs exactly one pair of markers"):
        tables.update_document(doc, tmp_path / "empty")


def test_cli_errors_name_the_argument(tmp_path, capsys):
    assert cli.main(["reproduce", "--only", "nope", "--list"]) == 2
    assert "--only: unknown run 'nope'" in capsys.readouterr().err
    assert cli.main(["reproduce", "--tables"]) == 2
    assert "--tables needs --doc" in capsys.readouterr().err
    assert cli.main(["reproduce", "--threads", "0", "--list"]) == 2
    assert "--threads must be >= 1" in capsys.readouterr().err
    assert cli.main(["reproduce", "--list", "--results", str(tmp_path)]) == 0
    listed = capsys.readouterr().out.splitlines()
    assert len(listed) == len(benchmark.plan()) and all("to run" in line for line in listed)
