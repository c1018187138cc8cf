"""The budget ladder: its queued experiments, and its summary read back from real DVC experiments."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from m3tr.errors import InputError
from m3tr.reports import ladder
from m3tr.reports.ladder_summary import (
    AWAY,
    TOWARD,
    finished_rungs,
    ladder_cell,
    read_ladder,
    summarise_rungs,
    write_ladder,
)
from m3tr.reports.report import ReportPaths
from test_reports import DATASETS, MINI_PAPER, SYNTHETIC, check, fake_metrics, study_models, write_fake_replicates

DVC = str(Path(sys.executable).with_name("dvc"))


def _params(tmp_path: Path, models: dict) -> Path:
    path = tmp_path / "params.yaml"
    path.write_text(yaml.safe_dump({"datasets": DATASETS, "synthetic": SYNTHETIC, "models": models,
                                    "train": {"epochs": 4, "max_steps_per_epoch": 75},
                                    "base": {"train": {"epochs": 5, "max_steps_per_epoch": 500}}}))
    return path


def test_queue_scales_every_claim_model_and_the_base(tmp_path, capsys):
    models = study_models()
    models["av2_m3tr_generalist"]["train"] = {"epochs": 9}
    models["av2_maptrv2"]["train"] = {"max_steps_per_epoch": 50}
    params = _params(tmp_path, models)
    claim = ladder.claim_models(params, "av2")
    # MapTRv2, 4 MapEX + 4 M3TR experts, the generalist and the naive one; not the query-encoder ablations
    assert len(claim) == 11 and not any("smp" in n for n in claim) and claim["av2_maptrv2"] == 50
    cmds = [ladder.queue_command(r, claim, ladder.base_steps(params)) for r in ladder.rungs([1, 4], [2])]
    assert [c[5] for c in cmds] == ["ladder-1x", "ladder-4x", "ladder-base2x"]
    assert "-S" not in cmds[0]  # 1x: the study as committed
    assert "++models.av2_maptrv2.train.max_steps_per_epoch=200" in cmds[1]
    assert "++models.av2_m3tr_generalist.train.max_steps_per_epoch=300" in cmds[1]
    assert cmds[2][6:8] == ["-S", "base.train.max_steps_per_epoch=1000"] and cmds[2].count("-S") == 1
    assert all(c[-11:] == [f"model@{n}" for n in claim] for c in cmds)  # nothing else runs


@pytest.mark.parametrize("edit, message", [
    (lambda m: m.pop("av2_maptrv2") and [m.pop(n) for n in list(m) if n.startswith("av2")], "no claim model"),
    (lambda m: m["av2_maptrv2"].update(train={"max_steps_per_epoch": None}), "models.av2_maptrv2"),
])
def test_queue_refuses_what_it_cannot_scale(tmp_path, edit, message):
    models = study_models()
    edit(models)
    with pytest.raises(InputError, match=message):
        ladder.claim_models(_params(tmp_path, models), "av2")
    with pytest.raises(InputError, match="repeat"):
        ladder.rungs([1, 1], [])


# A repository with a one-stage pipeline standing for the study: the stage copies the metrics
# and bootstrap replicates prepared for its `scale` parameter (committed under src/<scale>/) to
# metrics/ (in git, as the study's cache: false metrics) and bootstrap/ (DVC cache).
COPY = """import shutil, sys, yaml
s = yaml.safe_load(open("params.yaml"))["train"]["max_steps_per_epoch"]
for d in ("metrics", "bootstrap"):
    shutil.rmtree(d, ignore_errors=True)
    shutil.copytree(f"src/{s}/{d}", d)
"""
DVC_YAML = {"stages": {"evaluate": {"cmd": "python copy.py", "deps": ["src", "copy.py"], "params": ["train"],
                                    "outs": ["bootstrap"], "metrics": [{"metrics": {"cache": False}}]}}}


def _git(repo: Path, *args: str) -> str:
    env = {**os.environ, "GIT_AUTHOR_NAME": "t", "GIT_AUTHOR_EMAIL": "t@t", "GIT_COMMITTER_NAME": "t",
           "GIT_COMMITTER_EMAIL": "t@t"}
    return subprocess.run(["git", "-C", str(repo), *args], capture_output=True, text=True, check=True, env=env).stdout


def _scaled_study(root: Path, models: dict, gain: dict[str, float]) -> None:
    """metrics/ and bootstrap/ of every model, each mAP^C multiplied by gain[method or regime]."""
    paths = ReportPaths(metrics=root / "metrics", bootstrap=root / "bootstrap")
    paths.metrics.mkdir(parents=True)
    paths.bootstrap.mkdir()
    for name, spec in models.items():
        m = fake_metrics(name, spec, None)
        g = gain.get(spec["regime"], gain.get(spec["method"], 1.0))
        for entry in m["scenarios"].values():
            entry["mAP_C"] *= g
        (paths.metrics / f"{name}.json").write_text(json.dumps(m))
        write_fake_replicates(paths, name)


def test_summary_reads_the_rungs_back_from_dvc_experiments(tmp_path):
    repo = tmp_path / "repo"
    repo.mkdir()
    models = study_models()
    params = {"datasets": DATASETS, "synthetic": SYNTHETIC, "models": models,
              "train": {"epochs": 3, "max_steps_per_epoch": 1},
              "tables": {"datasets": ["av2", "nuscenes"], "mlflow": False, "profile": "unit"}}
    check(params)  # a valid study; the summary plans it from the experiments' params.yaml (no plan file in git)
    # 1x: the fake study; 4x: the generalist much better, MapTRv2 a little better
    _scaled_study(repo / "src" / "1", models, {})
    _scaled_study(repo / "src" / "4", models, {"generalist": 1.6, "maptrv2": 1.05})
    (repo / "copy.py").write_text(COPY)
    (repo / "dvc.yaml").write_text(yaml.safe_dump(DVC_YAML))
    (repo / "params.yaml").write_text(yaml.safe_dump(params))
    _git(repo, "init", "-q")
    subprocess.run([DVC, "init", "-q"], cwd=repo, check=True)
    (repo / ".gitignore").write_text("/bootstrap\n")
    _git(repo, "add", "-A")
    _git(repo, "commit", "-qm", "study")
    env = {**os.environ, "GIT_AUTHOR_NAME": "t", "GIT_AUTHOR_EMAIL": "t@t", "GIT_COMMITTER_NAME": "t",
           "GIT_COMMITTER_EMAIL": "t@t"}
    for rung, scale in (("1x", 1), ("4x", 4)):
        subprocess.run([DVC, "exp", "run", "-q", "-n", f"ladder-{rung}", "-S", f"train.max_steps_per_epoch={scale}"], cwd=repo,
                       check=True, env=env, capture_output=True)
    shutil.rmtree(repo / "bootstrap")  # the summary reads the experiments, not the workspace
    runs = finished_rungs(repo)
    assert [r.rung for r in runs] == ["1x", "4x"] and all(len(r.rev) == 40 for r in runs)
    out = summarise_rungs(runs, "av2", MINI_PAPER, repo)
    assert out["profile"] == "unit"  # the experiments' tables.profile
    one, four = out["rungs"]
    rows1 = {(c["claim"][:2], c["what"][:4]): c for c in one["comparisons"]}
    rows4 = {(c["claim"][:2], c["what"][:4]): c for c in four["comparisons"]}
    gen = ("3.", "mean")
    assert rows4[gen]["delta"] > rows1[gen]["delta"]
    assert rows4[gen]["change_from_1x"]["direction"] == TOWARD and rows1[gen]["change_from_1x"] is None
    assert rows4[("1.", "mean")]["change_from_1x"]["direction"] == AWAY  # MapTRv2 improved, the experts did not
    assert rows4[("2.", "mean")]["change_from_1x"]["value"] == pytest.approx(0.0, abs=1e-12)  # neither moved
    assert four["models"]["av2_maptrv2"]["mAP_C"] == pytest.approx(1.05 * one["models"]["av2_maptrv2"]["mAP_C"])
    assert not any(m.startswith("nuscenes") for m in four["models"])
    written = write_ladder(out, tmp_path / "ladder")
    md = (tmp_path / "ladder" / "ladder.md").read_text()
    assert "| 1x | 4x |" in md and TOWARD in md and AWAY in md
    assert "| boundaries_only: M3TR expert vs MapTRv2, same masked elements | divider_dashed |" in md
    assert read_ladder(tmp_path / "ladder" / "ladder.json", "av2")["rungs"][1]["rung"] == "4x"
    assert read_ladder(tmp_path / "ladder" / "ladder.json", "nuscenes") is None
    assert written[-1].stat().st_size > 10_000  # the figure
    cell = ladder_cell(out, *gen_key(four))
    assert cell.startswith("4x: +") and cell.endswith(")") and TOWARD in cell
    assert ladder_cell(None, "3.", "x") == ladder_cell(out, "no such", "claim") == "–"


def gen_key(rung: dict) -> tuple[str, str]:
    return next((c["claim"], c["what"]) for c in rung["comparisons"] if c["claim"].startswith("3."))


def test_a_broken_ladder_file_is_named(tmp_path):
    bad = tmp_path / "ladder.json"
    bad.write_text('{"rungs": []}')
    with pytest.raises(InputError, match="ladder.json: not a ladder summary"):
        read_ladder(bad)


def test_summary_without_experiments_says_how_to_make_them(tmp_path):
    _git(tmp_path, "init", "-q")
    with pytest.raises(InputError, match="m3tr ladder queue"):
        summarise_rungs(finished_rungs(tmp_path), "av2", None, tmp_path)
