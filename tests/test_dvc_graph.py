"""``dvc.yaml`` against the source: every stage depends on the code it imports, its paths are on
its ``cmd``, ``check`` comes before what it guards, the per-dataset stages follow ``datasets:``,
and ``dvc plots show`` renders offline."""

from __future__ import annotations

import ast
import json
import os
import shlex
import shutil
import subprocess
import sys
from functools import cache, lru_cache
from pathlib import Path

import pytest
import yaml

from conftest import REPO
from import_graph import closure, module_file

BIN = Path(sys.executable).parent
GUARDED = ("model", "complete")


@lru_cache(maxsize=1)
def stages() -> dict[str, dict]:
    """Every stage of the graph, ``foreach`` expanded by DVC itself: name -> cmd, deps, outs, params."""
    from dvc.repo import Repo

    repo = Repo(str(REPO))
    out = {}
    for stage in repo.index.stages:
        params = [key for dep in stage.deps if hasattr(dep, "params") for key in dep.params]
        out[stage.addressing] = {
            "cmd": stage.cmd,
            "deps": [d.def_path for d in stage.deps if not hasattr(d, "params")],
            "outs": [o.def_path for o in stage.outs],
            "params": params,
        }
    repo.close()
    return out


def _script(cmd: str) -> Path:
    words = shlex.split(cmd)
    script = next(w for w in words if w.startswith("stages/") and w.endswith(".py"))
    return REPO / script


def _covered(path: str, by: list[str]) -> bool:
    return any(path == d or path.startswith(d.rstrip("/") + "/") for d in by)


def test_every_stage_runs_a_stage_script():
    assert len(stages()) > 10
    for name, stage in stages().items():
        assert _script(stage["cmd"]).is_file(), name


def _code_deps(stage: dict) -> list[str]:
    """What a stage's deps say of its code: its own m3tr/ and stages/ deps, plus the files its
    script's code manifest lists (``reports/code/<script>.json``, as the ``code`` stage writes it:
    :func:`m3tr.imports.manifest`)."""
    code = [d for d in stage["deps"] if d.startswith(("m3tr/", "stages/")) or d in ("m3tr", "stages")]
    for dep in stage["deps"]:
        if dep.startswith("reports/code/"):
            script = REPO / "stages" / f"{Path(dep).stem}.py"
            code += list(_manifest(script)) if script.is_file() else []
    return code


@cache
def _manifest(script: Path) -> dict[str, str]:
    from m3tr.imports import manifest

    return manifest(script, REPO)


def test_deps_cover_every_module_a_stage_imports():
    """Each stage depends on its script's manifest (or the code itself), and the manifest lists the
    script and every module it imports (``tests/import_graph.py``: the ``ast`` reader of ``m3tr.imports``)."""
    missing = {}
    for name, stage in stages().items():
        script = _script(stage["cmd"])
        if name != "code":
            assert f"reports/code/{script.stem}.json" in stage["deps"], name
        needed = [str(script.relative_to(REPO))] + sorted(str(module_file(m).relative_to(REPO)) for m in closure(script))
        code = _code_deps(stage)
        lacking = [path for path in needed if not _covered(path, code)]
        if lacking:
            missing[name] = lacking
    assert not missing, f"dvc.yaml: stage deps lack the modules their scripts import: {missing}"


def test_the_code_stage_comes_first_and_reads_all_the_code():
    """``code`` depends on the whole ``m3tr`` and ``stages`` folders and writes the manifests every
    other stage depends on; its manifests list exactly the files of the import closure."""
    import networkx as nx
    from dvc.repo import Repo

    from m3tr.imports import manifest

    code = stages()["code"]
    assert sorted(code["deps"]) == ["m3tr", "stages"] and code["outs"] == ["reports/code"]
    for script in sorted((REPO / "stages").glob("*.py")):
        listed = set(manifest(script, REPO))
        assert listed == {f"stages/{script.name}"} | {str(module_file(m).relative_to(REPO)) for m in closure(script)}
    repo = Repo(str(REPO))
    by_name = {s.addressing: s for s in repo.index.graph.nodes}
    for name in by_name:
        if name != "code":
            assert nx.has_path(repo.index.graph, by_name[name], by_name["code"]), name
    repo.close()


def test_the_check_can_fail():
    """A stage whose manifest lacks one of the modules it imports is reported."""
    stage = stages()["model@maptrv2"]
    script = _script(stage["cmd"])
    deps = [d for d in _code_deps(stage) if d != "m3tr/study.py"]
    assert "m3tr.study" in closure(script)
    assert not _covered("m3tr/study.py", deps)


def _params_values(keys: list[str]) -> list[str]:
    """The string values (paths) of the declared params keys."""
    params = yaml.safe_load((REPO / "params.yaml").read_text())
    out = []

    def walk(value):
        if isinstance(value, dict):
            for v in value.values():
                walk(v)
        elif isinstance(value, list):
            for v in value:
                walk(v)
        elif isinstance(value, str):
            out.append(value)

    for key in keys:
        node = params
        for part in key.split("."):
            node = node[part]
        walk(node)
    return out


def test_paths_are_on_cmd():
    """Each data dep and out of a stage is a path on its cmd (or below one), or a path of a
    parameter the stage declares (``generate_nuscenes.output``, ``datasets.av2.root``, ...)."""
    bad = {}
    for name, stage in stages().items():
        on_cmd = [w for w in shlex.split(stage["cmd"]) if "/" in w or w in ("data", "models", "predictions", "metrics",
                                                                               "bootstrap", "reports", "completion", "changes")]
        from_params = _params_values(stage["params"])
        paths = [p for p in stage["deps"] + stage["outs"]
                 if not p.startswith(("m3tr/", "stages/", "reports/code/")) and p not in ("m3tr", "stages")]
        lacking = [p for p in paths if not _covered(p, on_cmd + from_params)]
        if lacking:
            bad[name] = lacking
    assert not bad, bad


def test_stage_scripts_have_no_path_defaults():
    """Options of the stage scripts: ``--params`` (from m3tr.stages) and flags; a path has no default."""
    for script in sorted((REPO / "stages").glob("*.py")):
        for node in ast.walk(ast.parse(script.read_text())):
            if isinstance(node, ast.Call) and getattr(node.func, "attr", "") == "add_argument":
                keywords = {k.arg: k for k in node.keywords}
                flag = "action" in keywords and ast.literal_eval(keywords["action"].value) == "store_true"
                assert flag or "default" not in keywords, f"{script.name}:{node.lineno}: an option with a default"


def test_check_comes_before_the_stages_it_guards():
    from dvc.repo import Repo

    repo = Repo(str(REPO))
    graph = repo.index.graph
    by_name = {s.addressing: s for s in graph.nodes}
    import networkx as nx

    check = by_name["check"]
    guarded = [n for n in by_name if n.split("@")[0] in GUARDED] + ["tables"]
    assert len(guarded) > 20
    for name in guarded:
        # DVC's graph points from a stage to the stages it depends on
        assert nx.has_path(graph, by_name[name], check), f"{name} does not depend on an output of check"
    repo.close()
    for name, stage in stages().items():
        if name.split("@")[0] in GUARDED:
            model = name.split("@")[1]
            assert f"reports/plan/{model}.json" in stage["deps"], name
    assert "reports/study_plan.json" in stages()["tables"]["deps"]


def test_per_dataset_stages_follow_the_datasets_section():
    datasets = yaml.safe_load((REPO / "params.yaml").read_text())["datasets"]
    for kind in ("split", "scenarios", "base"):
        assert {n.split("@")[1] for n in stages() if n.startswith(f"{kind}@")} == set(datasets)
    graph = yaml.safe_load((REPO / "dvc.yaml").read_text())["stages"]
    assert graph["split"]["foreach"] == graph["scenarios"]["foreach"] == graph["base"]["foreach"] == "${datasets}"


def test_one_stage_per_model_trains_predicts_and_scores_it():
    """Each model has one stage, ``model@<model>`` (``stages/model.py``): the training's deps
    (its plan file, its dataset's tables, sensor manifest, data check and base) and the
    evaluation's, the training's parameters through the plan file and the evaluation's
    sections whole, the outputs of both and its metrics file uncached."""
    params = yaml.safe_load((REPO / "params.yaml").read_text())
    graph = yaml.safe_load((REPO / "dvc.yaml").read_text())["stages"]
    assert "train" not in graph and "evaluate" not in graph and graph["model"]["foreach"] == "${models}"
    assert sorted(n.split("@")[1] for n in stages() if n.startswith("model@")) == sorted(params["models"])
    metrics = graph["model"]["do"]["metrics"]
    assert metrics == [{"metrics/${key}.json": {"cache": False}}]
    for name, spec in params["models"].items():
        stage, ds = stages()[f"model@{name}"], spec["dataset"]
        assert _script(stage["cmd"]) == REPO / "stages" / "model.py", name
        assert sorted(stage["deps"]) == sorted([
            "reports/code/model.json", f"reports/plan/{name}.json", f"data/labels/{ds}/samples.parquet",
            f"data/labels/{ds}/instances.parquet", f"data/split/{ds}/sample_splits.parquet",
            f"data/scenarios/{ds}/scenarios.parquet", f"data/scenarios/{ds}/scenario_samples.parquet",
            f"data/labels/{ds}/sensors.parquet", f"data/check/{ds}.json", f"models/base/{ds}"]), name
        assert sorted(stage["params"]) == sorted([f"models.{name}", "predict", "evaluate"]), name
        assert sorted(stage["outs"]) == sorted([
            f"models/{name}", f"plots/train/{name}.json", f"plots/val/{name}.json", f"predictions/{name}",
            f"bootstrap/{name}.parquet", f"plots/pr/{name}", f"metrics/{name}.json"]), name
    assert not (REPO / "stages" / "train.py").exists() and not (REPO / "stages" / "evaluate.py").exists()


def test_every_model_trains_after_its_datasets_base():
    """``model@<model>`` depends on ``models/base/<dataset>`` (written by ``base@<dataset>``, which
    reads its plan from ``check``) and on the ``base`` parameters (through its plan file); no
    other stage writes there."""
    import networkx as nx
    from dvc.repo import Repo

    params = yaml.safe_load((REPO / "params.yaml").read_text())
    for dataset in params["datasets"]:
        base = stages()[f"base@{dataset}"]
        assert base["outs"] == [f"models/base/{dataset}"] and f"reports/plan/base/{dataset}.json" in base["deps"]
        assert "base" in base["params"] and "train" in base["params"] and "model" in base["params"]
    for name, spec in params["models"].items():
        train = stages()[f"model@{name}"]
        # the base parameters reach model@ through its plan file (its "base" entry), which check writes
        assert f"models/base/{spec['dataset']}" in train["deps"] and f"reports/plan/{name}.json" in train["deps"], name
    assert "base" in stages()["check"]["params"]
    repo = Repo(str(REPO))
    by_name = {s.addressing: s for s in repo.index.graph.nodes}
    assert nx.has_path(repo.index.graph, by_name["model@m3tr_generalist"], by_name["base@av2"])
    assert nx.has_path(repo.index.graph, by_name["base@av2"], by_name["check"])
    assert not nx.has_path(repo.index.graph, by_name["model@m3tr_generalist"], by_name["base@nuscenes"])
    repo.close()


def test_a_fresh_clone_previews_the_whole_study(tmp_path):
    """``dvc repro --dry --force-downstream`` (README) on a fresh clone lists every stage and writes
    nothing. (Plain ``--dry`` stops at the first stage whose input an earlier stage has not
    written yet, here ``check`` on ``reports/code/check.json``: DVC's run-cache look-up hashes
    every dependency, treeverse/dvc#9021; a stage forced by its upstream skips that look-up.)"""
    head = subprocess.run(["git", "rev-parse", "HEAD"], cwd=REPO, capture_output=True, text=True, check=True).stdout
    clone = tmp_path / "clone"
    subprocess.run(["git", "clone", "-q", "--no-checkout", str(REPO), str(clone)], check=True)
    subprocess.run(["git", "checkout", "-q", head.strip()], cwd=clone, check=True)
    env = {**os.environ, "DVC_NO_ANALYTICS": "1", "PATH": f"{BIN}{os.pathsep}{os.environ['PATH']}"}
    proc = subprocess.run([str(BIN / "dvc"), "repro", "--dry", "--force-downstream"], cwd=clone, capture_output=True,
                          text=True, env=env)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    listed = [line.split("'")[1] for line in proc.stdout.splitlines() if line.startswith("Running stage '")]
    assert listed[:2] == ["code", "check"] and sorted(listed) == sorted(stages())
    status = subprocess.run(["git", "status", "--porcelain", "--ignored"], cwd=clone, capture_output=True, text=True)
    assert status.stdout.strip() in ("", "!! .dvc/tmp/")  # a preview writes no output


@pytest.fixture()
def plots_repo(tmp_path) -> Path:
    """A git + DVC repository with the project's dvc.yaml, params.yaml and plot template, and plot files."""
    for rel in ("dvc.yaml", "params.yaml", "vendor/vega/dvc_plots_offline.html"):
        (tmp_path / rel).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy(REPO / rel, tmp_path / rel)
    env = {**os.environ, "DVC_NO_ANALYTICS": "1"}
    subprocess.run(["git", "init", "-q"], cwd=tmp_path, check=True)
    subprocess.run([str(BIN / "dvc"), "init", "-q"], cwd=tmp_path, check=True, env=env)
    shutil.copy(REPO / ".dvc" / "config", tmp_path / ".dvc" / "config")
    # what model@maptrv2 writes (pr_curve_rows, training_curves)
    rows = [{"recall": r / 100, "divider_dashed": 1 - r / 100, "divider_solid": 0.5, "boundary": None,
             "centerline": 0.2, "ped_crossing": 0.1} for r in range(101)]
    (tmp_path / "plots" / "pr" / "maptrv2").mkdir(parents=True)
    (tmp_path / "plots" / "pr" / "maptrv2" / "ego_lane_masked.json").write_text(json.dumps(rows))
    for kind, row in (("train", {"train_loss": 10.0}), ("val", {"val_mAP_C": 10.0, "val_mAP": 20.0})):
        (tmp_path / "plots" / kind).mkdir(parents=True)
        (tmp_path / "plots" / kind / "maptrv2.json").write_text(json.dumps(
            [{"epoch": e, "step": 3 * e, **{k: v * e for k, v in row.items()}} for e in (1, 2)]))
    return tmp_path


def test_plots_show_renders_offline(plots_repo):
    proc = subprocess.run([str(BIN / "dvc"), "plots", "show", "-o", "out"], cwd=plots_repo, capture_output=True,
                          text=True, env={**os.environ, "DVC_NO_ANALYTICS": "1"})
    assert proc.returncode == 0, proc.stderr
    page = (plots_repo / "out" / "index.html").read_text()
    assert "<script src=" not in page and "cdn.jsdelivr" not in page  # nothing fetched
    assert 'var e="5.20.2"' in page and page.count("vegaEmbed(") >= 3  # vega inline; PR, loss, validation plots
    for title in ("plots/pr/maptrv2/ego_lane_masked.json", "plots/train/maptrv2.json", "plots/val/maptrv2.json"):
        spec = page.split(f'"text": "{title}"')[0].rsplit("var spec = ", 1)[1]
        assert '"values": [{' in spec, title  # the plot carries its data
    assert "precision (mAP^C curve" in page and "optimizer step" in page
