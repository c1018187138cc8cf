"""One error path: every stage and ``m3tr`` turn an error a user can cause into one line
``error: <message>`` on stderr and exit status 2; ``--debug`` / ``M3TR_DEBUG=1`` add the
traceback; a bug keeps its traceback."""

from __future__ import annotations

import importlib.util
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml

from conftest import REPO
from m3tr.config import Params
from m3tr.errors import (
    ConfigError,
    FieldError,
    InputError,
    M3trError,
    MissingFileError,
    SchemaError,
    one_line,
    run_main,
)
from m3tr.study import check_study, write_plan


def test_expected_error_classes_keep_their_builtin_bases():
    assert issubclass(ConfigError, ValueError) and issubclass(SchemaError, ValueError)
    assert issubclass(InputError, ValueError) and issubclass(MissingFileError, FileNotFoundError)
    assert all(issubclass(c, M3trError) for c in (ConfigError, FieldError, SchemaError, InputError, MissingFileError))
    assert str(FieldError("lidar.cnn_blocks", "must be >= 0, got -1")) == "lidar.cnn_blocks: must be >= 0, got -1"
    assert one_line("a\n  b\n\nc") == "a; b; c"


def _raise(exc: BaseException):
    def main(argv):
        raise exc
    return main


def test_run_main_prints_one_line_and_returns_2(capsys, monkeypatch):
    monkeypatch.delenv("M3TR_DEBUG", raising=False)
    seen = []
    assert run_main(lambda argv: seen.append(argv) or 0, ["--x", "--debug", "1"]) == 0
    assert seen == [["--x", "1"]]  # --debug is taken out before the command line parses
    for exc in (ConfigError("p.yaml:train.lr: must be >= 0, got -1"), MissingFileError("table not found: t.parquet"),
                FileNotFoundError(2, "No such file or directory", "x.bin"), InputError("multi\nline"),
                PermissionError(13, "Permission denied", "gt.parquet")):
        assert run_main(_raise(exc), []) == 2
        captured = capsys.readouterr()
        assert captured.out == "" and captured.err.count("\n") == 1 and captured.err.startswith("error: ")
    assert run_main(_raise(FileNotFoundError(2, "No such file or directory", "x.bin")), []) == 2
    assert capsys.readouterr().err == "error: [Errno 2] No such file or directory: 'x.bin'\n"


def test_debug_shows_the_traceback_and_bugs_keep_theirs(capsys, monkeypatch):
    monkeypatch.delenv("M3TR_DEBUG", raising=False)
    assert run_main(_raise(ConfigError("bad")), ["--debug"]) == 2
    err = capsys.readouterr().err
    assert "Traceback (most recent call last)" in err and err.endswith("error: bad\n")
    monkeypatch.setenv("M3TR_DEBUG", "1")
    assert run_main(_raise(ConfigError("bad")), []) == 2
    assert "Traceback" in capsys.readouterr().err
    monkeypatch.setenv("M3TR_DEBUG", "0")
    assert run_main(_raise(ConfigError("bad")), []) == 2
    assert capsys.readouterr().err == "error: bad\n"
    with pytest.raises(KeyError):  # not an expected error: a bug, with its traceback
        run_main(_raise(KeyError("internal")), [])
    with pytest.raises(ValueError):
        run_main(_raise(ValueError("internal")), [])


# --------------------------------------------------------------------------- every command line


def _params(tmp: Path, **sections) -> Path:
    params = yaml.safe_load((REPO / "params.yaml").read_text())
    for key, value in sections.items():
        section, _, sub = key.partition("__")
        if sub:
            params[section][sub] = value
        else:
            params[section] = value
    path = tmp / f"params_{len(list(tmp.glob('params_*.yaml')))}.yaml"
    path.write_text(yaml.safe_dump(params, sort_keys=False))
    return path


def _cases(tmp: Path) -> dict[str, tuple[list[str], str]]:
    """command name -> (arguments after the interpreter, a fragment of the expected message)."""
    stage = lambda name: str(REPO / "stages" / f"{name}.py")  # noqa: E731
    models = yaml.safe_load((REPO / "params.yaml").read_text())["models"]
    models["maptrv2"]["regime"] = "oracle"
    (tmp / "empty").mkdir()
    (tmp / "exp.json").write_text("dvc exp show printed no JSON")
    plans = tmp / "plan"  # what the check stage writes for the study's models
    write_plan(check_study(Params.load(REPO / "params.yaml"), ["av2", "nuscenes"]), tmp / "study_plan.json", plans)
    model = lambda name: ["--model", name, "--model-plan", str(plans / f"{name}.json")]  # noqa: E731
    (tmp / "badstages").mkdir()
    (tmp / "badstages" / "broken.py").write_text("def broken(:\n")
    tables = _user_tables(tmp)
    evaluate = lambda *a: ["-m", "m3tr.cli", "evaluate", *[str(v) for v in a]]  # noqa: E731
    complete = ["-m", "m3tr.cli", "complete", "--model", str(tmp / "no_model"), "--map", str(tmp / "map.json")]
    return {
        "code": ([stage("code"), "--stages", str(tmp / "badstages"), "--out", str(tmp / "code")],
                 "broken.py:1: not valid Python"),
        "check": ([stage("check"), "--params", str(_params(tmp, models=models)), "--out", str(tmp / "plan.json"),
                   "--model-plans", str(tmp / "plans")], "models.maptrv2.regime: 'oracle' is not allowed"),
        "generate": ([stage("generate"), "--params", str(_params(tmp, generate__workers=0)), "--out", str(tmp / "g"),
                      "--summary", str(tmp / "g.json")], "generate.workers: must be in [1, 64], got 0"),
        "convert_labels": ([stage("convert_labels"), "--dataset", "nope", "--params", str(REPO / "params.yaml"),
                            "--out", str(tmp / "l")], "datasets.nope: no such dataset"),
        "generate_nuscenes": ([stage("generate_nuscenes"), "--dataset", "nuscenes", "--out", str(tmp / "n"),
                               "--params", str(_params(tmp, generate_nuscenes__keyframe_every=0))],
                              "generate_nuscenes.keyframe_every: must be >= 1, got 0"),
        "convert_labels (nuScenes)": ([stage("convert_labels"), "--dataset", "nuscenes", "--params",
                                       str(_params(tmp, labels_nuscenes__patch_size_m=[0.0, 30.0])), "--out", str(tmp / "l")],
                                      "labels_nuscenes.patch_size_m[0]: must be > 0.0, got 0.0"),
        "check_data": ([stage("check_data"), "--dataset", "av2", "--plan", str(tmp / "study_plan.json"), "--data",
                        str(tmp / "empty"), "--out", str(tmp / "dc"), "--params", str(REPO / "params.yaml")],
                       "split metrics not found"),
        "split": ([stage("split"), "--dataset", "nope", "--params", str(REPO / "params.yaml"), "--labels", str(tmp / "empty"),
                   "--out", str(tmp / "s"), "--figures", str(tmp / "f")], "split.datasets: no entry for dataset 'nope'"),
        "scenarios": ([stage("scenarios"), "--dataset", "av2", "--labels", str(tmp / "empty"), "--split", str(tmp / "empty"),
                       "--out", str(tmp / "sc"), "--params", str(REPO / "params.yaml")], "samples table not found"),
        "base": ([stage("base"), "--dataset", "av2", "--base-plan", str(plans / "base" / "av2.json"), "--data",
                  str(tmp / "empty"), "--models", str(tmp / "m"), "--params", str(_params(tmp, base__train={"epochs": 0}))],
                 "base.train.epochs: must be >= 1, got 0"),
        "model": ([stage("model"), *model("nope"), "--data", str(tmp / "empty"), "--models", str(tmp / "m"),
                   "--loss-curve", str(tmp / "c.json"), "--val-curve", str(tmp / "v.json"), "--predictions", str(tmp / "p"),
                   "--metrics", str(tmp / "mt"), "--bootstrap", str(tmp / "b"), "--curves", str(tmp / "pr"),
                   "--params", str(REPO / "params.yaml")], "unknown model 'nope'"),
        "tables": ([stage("tables"), "--params", str(_params(tmp, tables__datasets=[])), "--plan", str(tmp / "study_plan.json"),
                    "--metrics", str(tmp / "mt"), "--bootstrap", str(tmp / "b"), "--data", str(tmp / "empty"),
                    "--predictions", str(tmp / "p"), "--models", str(tmp / "empty"), "--reports", str(tmp / "r")],
                   "tables.datasets: must not be empty"),
        "complete": ([stage("complete"), *model("m3tr_generalist"), "--data", str(tmp / "empty"), "--models", str(tmp / "empty"),
                      "--out", str(tmp / "c"), "--metrics", str(tmp / "mc"), "--params",
                      str(_params(tmp, complete__merge={"chamfer_m": 0.0}))],
                     "complete.merge.chamfer_m: must be > 0.0, got 0.0"),
        "stale": ([stage("stale"), "--dataset", "av2", "--data", str(tmp / "empty"), "--out", str(tmp / "st"), "--summary",
                   str(tmp / "st.json"), "--params", str(_params(tmp, stale__near_m=0.0))],
                  "stale.near_m: must be > 0.0, got 0.0"),
        "changes": ([stage("changes"), *model("m3tr_generalist"), "--data", str(tmp / "empty"), "--models", str(tmp / "empty"),
                     "--stale", str(tmp / "empty"), "--out", str(tmp / "chs"), "--metrics", str(tmp / "chm"), "--params",
                     str(_params(tmp, changes__annotation_m=0.0))],
                    "changes.annotation_m: must be > 0.0, got 0.0"),
        "m3tr evaluate": (["-m", "m3tr.cli", "evaluate", "--gt", str(tmp / "gt.parquet"), "--pred", str(tmp / "p.parquet")],
                          "ground-truth table not found"),
        "m3tr show": (["-m", "m3tr.cli", "show", str(tmp / "no_log")], "not an AV2 log directory"),
        "m3tr profile": (["-m", "m3tr.cli", "profile", "huge"], "unknown profile 'huge'"),
        "m3tr seeds": (["-m", "m3tr.cli", "seeds", "--model", "maptrv2", "--exp-json", str(tmp / "exp.json")],
                       "not the JSON of 'dvc exp show --json'"),
        "m3tr ladder": (["-m", "m3tr.cli", "ladder", "summarise", "--repo", str(tmp / "empty")],
                        "not a git repository"),
        "m3tr complete": (["-m", "m3tr.cli", "complete", "--model", str(tmp / "empty"), "--log", str(tmp / "no_log"),
                           "--map", str(tmp / "map.json"), "--drop-classes", "lanes", "--out", str(tmp / "completed")],
                          "--drop-classes: unknown class(es) ['lanes']"),
        "m3tr changes": (["-m", "m3tr.cli", "changes", "--model", str(tmp / "empty"), "--log", str(tmp / "no_log"),
                          "--annotations", str(tmp / "no_annotations.json"), "--out", str(tmp / "ch")],
                         "TbV annotation file not found"),
        "m3tr evaluate --out onto --pred": (evaluate("--gt", tables["gt"], "--pred", tables["pred"], "--out", tables["pred"]),
                                            "is the input --pred; an output may not be, contain or lie inside an input"),
        "m3tr evaluate ground truth twice": (evaluate("--gt", tables["gt_twice"], "--pred", tables["pred"]),
                                             "ground-truth row 1 repeats row 0 in every column"),
        "m3tr evaluate 1e39": (evaluate("--gt", tables["gt"], "--pred", tables["pred_1e39"]),
                               "user_pred_1e39.parquet: prediction row 0: coordinate 1e+39 in 'points' does not fit in float32"),
        "m3tr complete --out onto --log": ([*complete, "--log", str(tmp / "empty"), "--out", str(tmp / "empty")],
                                           "is the input --log"),
        "m3tr complete --min-score nan": ([*complete, "--log", str(tmp / "no_log"), "--out", str(tmp / "c2"),
                                           "--min-score", "nan"], "--min-score: must be a score in [0, 1], got nan"),
    }


def _user_tables(tmp: Path) -> dict[str, Path]:
    """Small ground-truth and prediction tables for ``m3tr evaluate``."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    pts = [[0.0, 0.0, 0.0], [10.0, 0.0, 0.0]]
    paths = {name: tmp / f"user_{name}.parquet" for name in ("gt", "gt_twice", "pred", "pred_1e39")}
    pq.write_table(pa.table({"sample_id": ["a"], "cls": ["boundary"], "points": [pts]}), paths["gt"])
    pq.write_table(pa.table({"sample_id": ["a", "a"], "cls": ["boundary"] * 2, "points": [pts, pts]}), paths["gt_twice"])
    for name, first in (("pred", 0.0), ("pred_1e39", 1e39)):
        pq.write_table(pa.table({"sample_id": ["a"], "cls": ["boundary"], "score": [0.9],
                                 "points": [[[first, 0.0, 0.0], [10.0, 0.0, 0.0]]]}), paths[name])
    return paths


@pytest.fixture(scope="module")
def runs(tmp_path_factory) -> dict[str, tuple[subprocess.CompletedProcess, str]]:
    """Every command line with a bad input, run concurrently (each fails at its start)."""
    tmp = tmp_path_factory.mktemp("errors")
    env = {**os.environ, "PYTHONPATH": f"{REPO}{os.pathsep}{os.environ.get('PYTHONPATH', '')}", "OMP_NUM_THREADS": "1"}
    env.pop("M3TR_DEBUG", None)
    procs = {}
    for name, (args, fragment) in _cases(tmp).items():
        procs[name] = (subprocess.Popen([sys.executable, *args], cwd=REPO, env=env, stdout=subprocess.PIPE,
                                        stderr=subprocess.PIPE, text=True), fragment)
    out = {}
    deadline = time.monotonic() + 600
    for name, (proc, fragment) in procs.items():
        stdout, stderr = proc.communicate(timeout=max(1.0, deadline - time.monotonic()))
        out[name] = (subprocess.CompletedProcess(proc.args, proc.returncode, stdout, stderr), fragment)
    return out


COMMANDS = ["code", "check", "generate", "convert_labels", "generate_nuscenes", "convert_labels (nuScenes)", "split", "scenarios",
            "check_data",
            "base", "model", "tables", "complete", "stale", "changes", "m3tr evaluate", "m3tr show", "m3tr profile",
            "m3tr seeds", "m3tr ladder", "m3tr complete", "m3tr changes", "m3tr evaluate --out onto --pred",
            "m3tr evaluate ground truth twice",
            "m3tr evaluate 1e39", "m3tr complete --out onto --log", "m3tr complete --min-score nan"]


def test_every_stage_and_subcommand_is_covered():
    from m3tr.cli import SUBCOMMANDS

    assert {p.stem for p in (REPO / "stages").glob("*.py")} <= set(COMMANDS)
    assert {f"m3tr {name}" for name in SUBCOMMANDS} <= set(COMMANDS)


@pytest.mark.parametrize("name", COMMANDS)
def test_bad_input_is_one_line_and_exit_2(runs, name):
    proc, fragment = runs[name]
    assert proc.returncode == 2, (name, proc.stderr[-3000:])
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1, (name, proc.stderr[-3000:])
    assert lines[0].startswith("error: ") and fragment in lines[0], (name, lines[0])


def test_debug_flag_on_a_stage_prints_the_traceback(tmp_path):
    env = {**os.environ, "PYTHONPATH": f"{REPO}{os.pathsep}{os.environ.get('PYTHONPATH', '')}"}
    proc = subprocess.run([sys.executable, str(REPO / "stages" / "check.py"), "--params", str(tmp_path / "none.yaml"),
                           "--out", str(tmp_path / "plan.json"), "--model-plans", str(tmp_path / "plan"), "--debug"],
                          cwd=REPO, env=env, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 2
    assert "Traceback (most recent call last)" in proc.stderr
    assert proc.stderr.strip().splitlines()[-1] == f"error: parameter file not found: {tmp_path / 'none.yaml'}"


# --------------------------------------------------------------------------- params.yaml, strict at every level


@pytest.fixture(scope="module")
def check_stage():
    spec = importlib.util.spec_from_file_location("check_stage", REPO / "stages" / "check.py")
    stage = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(stage)
    return stage


def _edited(edit) -> dict:
    params = yaml.safe_load((REPO / "params.yaml").read_text())
    edit(params)
    return params


def _rename_model(old: str, new: str):
    def edit(params):
        params["models"] = {new if k == old else k: v for k, v in params["models"].items()}
    return edit


def _set(path: str, value):
    def edit(params):
        *parents, last = path.split(".")
        node = params
        for key in parents:
            node = node[key]
        node[last] = value
    return edit


#: case -> (edit of the default params.yaml, fragment of the one error line of the check stage)
STRICT_CASES = {
    "unknown section": (lambda p: p.update(trian={"epochs": 1}),
                        ":" + " unknown section(s) ['trian']; sections: ['datasets', 'synthetic', 'generate',"),
    "model name with ..": (_rename_model("maptrv2", "../../escaped_plan"),
                           ":models.../../escaped_plan: a model name is an identifier (letters, digits and _"),
    "absolute model name": (_rename_model("maptrv2", "/tmp/escaped_plan"),
                            ":models./tmp/escaped_plan: a model name is an identifier"),
    "dataset name with /": (lambda p: p["datasets"].update({"av2/x": p["datasets"]["av2"]}),
                            ":datasets.av2/x: a dataset name is an identifier"),
    "evaluate.split train": (_set("evaluate.split", "train"),
                             ":evaluate.split: 'train' is not allowed; allowed values: ['val', 'test']"),
    "evaluate.load_interval 0": (_set("evaluate.load_interval", 0), ":evaluate.load_interval: must be >= 1, got 0"),
    "negative threshold": (_set("evaluate.thresholds_m", [0.5, -1.0]), ":evaluate.thresholds_m[1]: must be > 0.0, got -1.0"),
    "infinite threshold": (_set("evaluate.thresholds_m", [float("inf")]),
                           ":evaluate.thresholds_m[0]: expected a finite number, got inf"),
    "unknown complete model": (_set("complete.models", ["m3tr_generalist", "nope"]),
                               ":complete.models: unknown model(s) ['nope']; models in "),
    "complete model of another dataset": (_set("complete.models", ["nuscenes_m3tr_generalist"]),
                                          ":complete.models: ['nuscenes_m3tr_generalist'] are not models of the dataset 'av2'"),
    "unknown change baseline": (_set("changes.baseline", "nope"),
                                ":changes: unknown model(s) ['nope'] (changes.models, changes.baseline)"),
    "change model of another dataset": (_set("changes.models", ["nuscenes_m3tr_generalist"]),
                                        ":changes: ['nuscenes_m3tr_generalist'] are not models of the dataset 'av2'"),
    "stale priors of a nuScenes dataset": (_set("stale.datasets", ["nuscenes"]),
                                           ":stale.datasets: ['nuscenes'] are not AV2-layout datasets"),
    "unknown change type": (_set("stale.rates", {"divider_moved": 0.1}),
                            ":stale.rates: unknown change type(s) ['divider_moved']"),
    "synthetic world without its stage": (lambda p: p["synthetic"].update(generate={}),
                                          ":datasets.av2: synthetic: true, but no entry of synthetic: writes its root"),
    "dataset without a split entry": (lambda p: p["split"]["datasets"].pop("nuscenes"),
                                      ":split.datasets: no entry for dataset(s) ['nuscenes'] of the datasets: section"),
    "evaluated dataset without dims": (lambda p: p["evaluate"]["dims"].pop("nuscenes"),
                                       ":evaluate.dims: no entry for dataset(s) ['nuscenes'] that models are evaluated on"),
    "train.lr inf": (_set("train.lr", float("inf")), ":train.lr: expected a finite number, got inf"),
    "NaN in model": (_set("model.loss.cls", float("nan")), ".model.loss.cls: expected a finite number, got nan"),
    "-inf in a model's train override": (_set("models.maptrv2.train", {"lr": float("-inf")}),
                                         ":train.lr: expected a finite number, got -inf"),
    "-inf in generate": (_set("generate.lane_width_m", [float("-inf"), 3.9]),
                         ":generate.lane_width_m[0]: expected a finite number, got -inf"),
    "predict.score_threshold NaN": (_set("predict.score_threshold", float("nan")),
                                    ":predict.score_threshold: expected a finite number, got nan"),
}


@pytest.mark.parametrize("case", list(STRICT_CASES))
def test_check_refuses_what_a_later_stage_would(check_stage, tmp_path, capsys, case):
    edit, fragment = STRICT_CASES[case]
    params = tmp_path / "params.yaml"
    params.write_text(yaml.safe_dump(_edited(edit), sort_keys=False))
    plans = tmp_path / "out" / "reports" / "plan"
    args = ["--params", str(params), "--out", str(tmp_path / "out" / "plan.json"), "--model-plans", str(plans)]
    capsys.readouterr()
    assert run_main(check_stage.main, args) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith(f"error: {params}"), err
    assert fragment in err, err
    assert not (tmp_path / "out").exists()  # refused before anything is written
    assert not list(tmp_path.rglob("escaped_plan*"))


def test_check_accepts_the_default_params(check_stage, tmp_path, capsys):
    args = ["--params", str(REPO / "params.yaml"), "--out", str(tmp_path / "plan.json"), "--model-plans", str(tmp_path / "plan")]
    assert run_main(check_stage.main, args) == 0
    assert sorted(p.stem for p in (tmp_path / "plan").glob("*.json")) == sorted(yaml.safe_load(
        (REPO / "params.yaml").read_text())["models"])


def test_a_duplicate_key_is_an_error_naming_key_and_lines(check_stage, tmp_path, capsys):
    text = (REPO / "params.yaml").read_text()
    lines = text.splitlines(keepends=True)
    first = next(i for i, line in enumerate(lines) if line.startswith("  epochs: 4"))  # train.epochs
    lines.insert(first + 3, "  epochs: 40\n")
    params = tmp_path / "params.yaml"
    params.write_text("".join(lines))
    args = ["--params", str(params), "--out", str(tmp_path / "plan.json"), "--model-plans", str(tmp_path / "plan")]
    capsys.readouterr()
    assert run_main(check_stage.main, args) == 2
    err = capsys.readouterr().err
    assert err == (f"error: {params}:{first + 4}: duplicate key 'epochs' (first given at line {first + 1}); "
                   f"a key may appear once in a mapping\n")


def test_the_yaml_loader_refuses_duplicates_at_every_level(tmp_path):
    from m3tr.config import StrictLoader, load_yaml

    path = tmp_path / "p.yaml"
    for text, key, line, first in [("a: 1\nb: 2\na: 3\n", "a", 3, 1), ("s:\n  x: {k: 1, k: 2}\n", "k", 2, 2),
                                   ("- {m: 1}\n- n: 1\n  n: 2\n", "n", 3, 2), ("1: a\n1: b\n", 1, 2, 1)]:
        path.write_text(text)
        with pytest.raises(ConfigError) as err:
            load_yaml(path)
        assert str(err.value).startswith(f"{path}:{line}: duplicate key {key!r} (first given at line {first})")
    path.write_text("base: &b {x: 1, y: 2}\nother:\n  <<: *b\n  y: 3\n")  # a merge key overrides, as YAML says
    assert load_yaml(path) == {"base": {"x": 1, "y": 2}, "other": {"x": 1, "y": 3}}
    assert issubclass(StrictLoader, getattr(yaml, "CSafeLoader", yaml.SafeLoader))  # libyaml where PyYAML has it
