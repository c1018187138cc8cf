"""The whole study as users run it: ``dvc repro`` on the tiny profile in a fresh clone.

A copy of the repository's files goes to a temporary directory, becomes a git repository,
gets the tiny profile applied and committed, and runs the real DVC graph. Then: every
table and the HTML report exist; a second ``dvc repro`` runs nothing; changing one
parameter of one model re-runs only that model's stages and the report; MLflow holds a run
with metrics for every model, nested under the study's parent run; a queued learning-rate
sweep runs and ``dvc exp show`` lists its metrics.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml

from conftest import REPO
from test_no_leftovers import assert_nothing_left, marked_env

pytestmark = pytest.mark.slow

BIN = Path(sys.executable).parent
TABLES = (
    "table1_av2_map_completion", "table2_masking_ablation", "table3_query_encoder_ablation",
    "table4_nuscenes_map_completion", "table5_av2_all_elements", "table6_label_features",
)
TIMINGS: dict[str, float] = {}
#: Every command of this module runs with MARKER in its environment: none may leave a process behind.
MARKED_ENV, MARKER = marked_env()
#: The test runs the study of one dataset: the nuScenes-style one needs 6 models (the AV2-style
#: tables 13), which keeps the 6 model@ processes within a few minutes.
STUDY_DATASET = "nuscenes"


def one_dataset_study(params_path: Path, dataset: str) -> None:
    """Restrict a params.yaml to the models and tables of one dataset (what a user with one dataset does)."""
    params = yaml.safe_load(params_path.read_text())
    params["datasets"] = {dataset: params["datasets"][dataset]}
    params["models"] = {k: v for k, v in params["models"].items() if v["dataset"] == dataset}
    params["tables"]["datasets"] = [dataset]
    params["complete"]["models"] = [m for m in params["complete"]["models"] if m in params["models"]]
    params["stale"]["datasets"] = [d for d in params["stale"]["datasets"] if d in params["datasets"]]
    if params["changes"]["baseline"] not in params["models"]:
        params["changes"]["models"] = []
    params["changes"]["models"] = [m for m in params["changes"]["models"] if m in params["models"]]
    params["tables"]["qualitative"]["dataset"] = dataset
    params["tables"]["qualitative"]["scenarios"] = ["boundaries_only", "centerlines_only"]
    params_path.write_text(yaml.safe_dump(params, sort_keys=False))


def sh(args: list[str], cwd: Path, timeout: float = 900, check: bool = True) -> subprocess.CompletedProcess:
    env = {**MARKED_ENV, "PATH": f"{BIN}{os.pathsep}{os.environ.get('PATH', '')}", "OMP_NUM_THREADS": "1",
           "DVC_NO_ANALYTICS": "1", "GIT_AUTHOR_NAME": "m3tr", "GIT_AUTHOR_EMAIL": "m3tr@localhost",
           "GIT_COMMITTER_NAME": "m3tr", "GIT_COMMITTER_EMAIL": "m3tr@localhost"}
    env.pop("MLFLOW_TRACKING_URI", None)
    proc = subprocess.run(args, cwd=cwd, env=env, capture_output=True, text=True, timeout=timeout)
    if check and proc.returncode != 0:
        raise AssertionError(f"{' '.join(args)} failed ({proc.returncode}):\n{proc.stdout[-4000:]}\n{proc.stderr[-6000:]}")
    return proc


def dvc(*args: str, cwd: Path, **kw) -> subprocess.CompletedProcess:
    return sh([str(BIN / "dvc"), *args], cwd, **kw)


def ran_stages(output: str) -> set[str]:
    """Stages ``dvc repro`` executed (not those it restored from the run cache or skipped)."""
    return set(re.findall(r"Running stage '([^']+)'", output))


def tiny_clone(clone: Path) -> Path:
    """A git repository at ``clone`` with the project's files (what a clone has) and the tiny
    profile applied, not yet committed."""
    listed = sh(["git", "ls-files", "--cached", "--others", "--exclude-standard", "-z"], REPO).stdout.split("\0")
    for rel in filter(None, listed):
        src = REPO / rel
        if src.is_file() and not rel.startswith(("data/", "models/", "predictions/", "metrics/", "mlruns/")):
            dst = clone / rel
            dst.parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(src, dst)
    sh(["git", "init", "-q"], clone)
    sh([str(BIN / "python"), "-m", "m3tr.cli", "profile", "tiny", "--apply"], clone)
    return clone


@pytest.fixture(scope="module")
def repo(tmp_path_factory) -> Path:
    """A committed clone of the project with the tiny profile applied, after one ``dvc repro``."""
    root = tmp_path_factory.mktemp("study")
    clone = tiny_clone(root / "m3tr")
    one_dataset_study(clone / "params.yaml", STUDY_DATASET)
    sh(["git", "add", "-A"], clone)
    sh(["git", "commit", "-qm", "tiny study"], clone)
    start = time.perf_counter()
    proc = dvc("repro", cwd=clone, timeout=1500)
    TIMINGS["first dvc repro"] = time.perf_counter() - start
    (root / "repro.log").write_text(proc.stdout + proc.stderr)
    assert_nothing_left(MARKER)
    return clone


def test_a_one_dataset_study_has_no_stage_of_the_other(repo: Path):
    stages = dvc("stage", "list", "--name-only", cwd=repo).stdout.split()
    other = "av2" if STUDY_DATASET == "nuscenes" else "nuscenes"
    # the synthetic nuScenes layout is written from the synthetic AV2-layout world: generate@av2 stays
    assert not [s for s in stages if s.endswith(f"@{other}") and s != "generate@av2"], stages
    assert {"generate@av2", f"generate_nuscenes@{STUDY_DATASET}", f"check_data@{STUDY_DATASET}"} <= set(stages)


def test_repro_writes_every_table_and_the_report(repo: Path):
    for stem in TABLES:
        for ext in ("md", "tex"):
            path = repo / "reports" / "tables" / f"{stem}.{ext}"
            assert path.is_file() and path.stat().st_size > 200, path
    md = (repo / "reports" / "tables" / "table4_nuscenes_map_completion.md").read_text()
    assert "Profile: tiny" in md and "synthetic" in md and "| M3TR generalist | mean |" in md
    table1 = (repo / "reports" / "tables" / "table1_av2_map_completion.md").read_text()
    assert "No dataset of the av2 layout is part of this study" in table1
    assert "## Paper" in md  # the paper's numbers come with the repository
    page = (repo / "reports" / "index.html").read_text()
    assert page.count("<table>") >= 6 and "data:image/png;base64," in page
    # bootstrap intervals: in every metrics file, the replicates beside them, the claims decided by them
    for name in _params(repo)["models"]:
        metrics = json.loads((repo / "metrics" / f"{name}.json").read_text())
        assert metrics["bootstrap"]["samples"] > 0 and (repo / "bootstrap" / f"{name}.parquet").is_file(), name
        assert all("mAP_C_ci" in entry for entry in metrics["scenarios"].values()), name
    claims = (repo / "reports" / "tables" / "claims.md").read_text()
    assert "Δ = A − B [95% CI]" in claims and re.search(r"\| (reproduced|contradicted|undecided|n/a) \|", claims)
    print(f"\nfirst dvc repro (tiny): {TIMINGS['first dvc repro']:.0f} s")


def test_second_repro_does_nothing(repo: Path):
    status = dvc("status", "--json", cwd=repo)
    assert json.loads(status.stdout or "{}") == {}
    again = dvc("repro", cwd=repo)
    assert ran_stages(again.stdout) == set(), again.stdout[-2000:]


def _params(repo: Path) -> dict:
    return yaml.safe_load((repo / "params.yaml").read_text())


def _one_model(repo: Path, method: str = "mapex") -> str:
    return next(name for name, spec in _params(repo)["models"].items() if spec["method"] == method)


def test_one_method_parameter_reruns_only_its_stages(repo: Path):
    name = _one_model(repo)
    params = _params(repo)
    entry = params["models"][name]
    lr = float((entry.get("train") or {}).get("lr", params["train"]["lr"]))
    entry.setdefault("train", {})["lr"] = lr * 0.5
    (repo / "params.yaml").write_text(yaml.safe_dump(params, sort_keys=False))
    changed = set(json.loads(dvc("status", "--json", cwd=repo).stdout or "{}"))
    assert f"model@{name}" in changed
    assert not {s for s in changed if "@" in s and not s.endswith(f"@{name}")}, changed
    start = time.perf_counter()
    proc = dvc("repro", cwd=repo)
    TIMINGS["one-model repro"] = time.perf_counter() - start
    ran = ran_stages(proc.stdout)
    # `check` validates the models section in a second and re-runs with it, and so does the data
    # check of the model's dataset (it reads the study plan); their outputs the model reads are unchanged
    assert ran - {"check", f"check_data@{STUDY_DATASET}"} == {f"model@{name}", "tables"}, ran
    assert json.loads(dvc("status", "--json", cwd=repo).stdout or "{}") == {}
    sh(["git", "commit", "-qam", f"{name}: half learning rate"], repo)


def test_mlflow_holds_every_model_run_with_metrics(repo: Path):
    import mlflow

    uri = f"sqlite:///{repo / 'mlflow.db'}"
    client = mlflow.tracking.MlflowClient(tracking_uri=uri)
    mlflow.set_tracking_uri(uri)
    frame = mlflow.search_runs(search_all_experiments=True)
    by_name = {}
    for _, row in frame.iterrows():
        by_name.setdefault(row["tags.mlflow.runName"], []).append(row)
    for name in _params(repo)["models"]:
        assert name in by_name, f"no MLflow run for model {name}"
        run = client.get_run(by_name[name][-1]["run_id"])
        assert any(k.startswith(("val/evaluate/", "test/evaluate/")) and k.endswith("/mAP_C") for k in run.data.metrics), \
            (name, sorted(run.data.metrics)[:10])
        assert run.data.tags.get("mlflow.parentRunId"), f"{name} is not nested under a study run"
    parents = frame[frame.get("tags.m3tr.role") == "study"]
    assert len(parents) >= 1


def test_queued_learning_rate_sweep(repo: Path):
    name = _one_model(repo, "maptrv2")
    for lr in ("0.001", "0.003"):
        # `++` adds the key when the model entry has no train overrides yet (DVC's Hydra syntax)
        dvc("exp", "run", "--queue", "-S", f"++models.{name}.train.lr={lr}", cwd=repo)
    start = time.perf_counter()
    dvc("exp", "run", "--run-all", cwd=repo, timeout=1500)
    TIMINGS["2-point sweep"] = time.perf_counter() - start
    assert_nothing_left(MARKER)  # the queue's workers end with the command
    shown = json.loads(dvc("exp", "show", "--json", cwd=repo).stdout)
    text = json.dumps(shown)
    exps = [e for rev in shown for e in (rev.get("experiments") or [])]
    assert len(exps) >= 2, text[:2000]
    for exp in exps:
        data = exp["revs"][0]["data"]
        lr = data["params"]["params.yaml"]["data"]["models"][name]["train"]["lr"]
        assert lr in (0.001, 0.003)
        metrics = data["metrics"]
        assert f"metrics/{name}.json" in metrics, sorted(metrics)
        print(f"\n{exp['name']}: lr={lr}")
    # the experiments' training runs land in the repository's MLflow store, tagged with their name
    import mlflow

    mlflow.set_tracking_uri(f"sqlite:///{repo / 'mlflow.db'}")
    frame = mlflow.search_runs(search_all_experiments=True)
    tagged = set(frame.get("tags.dvc_exp", []).dropna()) if "tags.dvc_exp" in frame else set()
    assert {e["name"] for e in exps} <= tagged, (sorted(tagged), [e["name"] for e in exps])
    print("timings: " + ", ".join(f"{k} {v:.0f} s" for k, v in TIMINGS.items()))
