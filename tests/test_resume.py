"""A ``dvc repro`` killed during training resumes on the next run of the same command and ends
with the weights of an uninterrupted run; a checkpoint of other parameters is never resumed;
a re-run for the evaluation's parameters alone does not train again.

One model (``maptrv2`` on the AV2-style tiny world, fine-tuned from the shared base) in a
fresh clone: the data stages and ``base@av2`` run once, then ``dvc repro model@maptrv2`` is
killed (SIGKILL to DVC and the stage, as a power cut would) right after a mid-epoch
checkpoint; the same command after a parameter change trains from scratch, after the change
is undone it resumes; ``dvc repro -f`` with the kept state deleted then trains uninterrupted,
and both trainings end with the same weights bit for bit. Then: a changed ``evaluate:`` key
re-runs the stage, which restores the kept finished training and scores with the new key; a
changed training parameter trains again; a damaged kept state is ignored and the model trains.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import signal
import subprocess
from pathlib import Path

import pytest
import torch
import yaml

from test_pipeline import BIN, dvc, ran_stages, sh, tiny_clone

pytestmark = pytest.mark.slow

MODEL = "maptrv2"
#: Killed right after this checkpoint (epoch 1 of 2 has 4 optimizer steps).
KILL_AFTER = "checkpoint at step 3 "


@pytest.fixture(scope="module")
def repo(tmp_path_factory) -> Path:
    """A committed tiny clone whose data stages for ``maptrv2`` have run."""
    clone = tiny_clone(tmp_path_factory.mktemp("resume") / "m3tr")
    params = yaml.safe_load((clone / "params.yaml").read_text())
    # every model stays in models: (check, which model@ depends on, plans the whole study);
    # only model@maptrv2 and the data stages it needs run
    params["train"].update(checkpoint_every_steps=1, max_steps_per_epoch=4, epochs=2)
    (clone / "params.yaml").write_text(yaml.safe_dump(params, sort_keys=False))
    sh(["git", "add", "-A"], clone)
    sh(["git", "commit", "-qm", "tiny study of one model"], clone)
    dvc("repro", "base@av2", cwd=clone, timeout=1500)  # the data stages and the shared base maptrv2 starts from
    return clone


def _killed_repro(repo: Path) -> str:
    env = {**os.environ, "PATH": f"{BIN}{os.pathsep}{os.environ.get('PATH', '')}", "OMP_NUM_THREADS": "1"}
    env.pop("MLFLOW_TRACKING_URI", None)
    proc = subprocess.Popen([str(BIN / "dvc"), "repro", f"model@{MODEL}"], cwd=repo, env=env, text=True,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, start_new_session=True)
    out = []
    try:
        for line in proc.stdout:
            out.append(line)
            if KILL_AFTER in line:
                os.killpg(proc.pid, signal.SIGKILL)  # DVC and the training, at once
                break
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
        proc.wait(timeout=60)
    text = "".join(out)
    assert KILL_AFTER in text, text[-4000:]
    return text


def _output(proc: subprocess.CompletedProcess) -> str:
    return proc.stdout + proc.stderr  # DVC passes the stage's log (stderr) through


def _resumed_step(output: str) -> int | None:
    found = re.findall(r"resumed \S+ at epoch \d+, item \d+, step (\d+)", output)
    return int(found[-1]) if found else None


def _weights(repo: Path) -> dict[str, dict[str, torch.Tensor]]:
    return {name: torch.load(repo / "models" / MODEL / name, map_location="cpu", weights_only=True)["model"]
            for name in ("checkpoint.pt", "best.pt")}


def test_killed_repro_resumes_and_ends_with_the_uninterrupted_weights(repo: Path):
    _killed_repro(repo)
    work = repo / "checkpoints" / MODEL
    killed = [d.name for d in work.iterdir()]
    assert len(killed) == 1 and (work / killed[0] / "checkpoint.pt").is_file()
    assert not (repo / "models" / MODEL / "run.json").exists()

    # another parameter after the kill: the checkpoint is not resumed (and is kept)
    params = yaml.safe_load((repo / "params.yaml").read_text())
    params["train"]["lr"] = params["train"]["lr"] / 2
    (repo / "params.yaml").write_text(yaml.safe_dump(params, sort_keys=False))
    other = _output(dvc("repro", f"model@{MODEL}", cwd=repo))
    assert _resumed_step(other) is None, other[-3000:]
    assert "interrupted training(s) of other parameters or data kept" in other
    # the killed state stays; the other parameters' finished training is kept beside it
    kept = sorted(d.name for d in work.iterdir())
    assert len(kept) == 2 and killed[0] in kept, kept
    (other_fp,) = [name for name in kept if name != killed[0]]
    assert (work / other_fp / "finished.json").is_file()
    assert not (work / killed[0] / "finished.json").exists()

    # the same parameters as the killed run: it resumes from its last checkpoint
    sh(["git", "checkout", "params.yaml"], repo)
    resumed = _output(dvc("repro", f"model@{MODEL}", cwd=repo))
    step = _resumed_step(resumed)
    assert step is not None and 3 <= step < 8, resumed[-3000:]
    assert "8 steps" in resumed
    after_kill = _weights(repo)
    # finished: the resumed folder keeps the finished training, and only the latest finished
    # training is kept (the other parameters' one is removed)
    assert [d.name for d in work.iterdir()] == killed and (work / killed[0] / "finished.json").is_file()

    # an uninterrupted run of the same stage ends with the same weights, bit for bit (the kept
    # finished training deleted, or the forced run would restore it)
    shutil.rmtree(repo / "checkpoints")
    fresh = _output(dvc("repro", "-f", "-s", f"model@{MODEL}", cwd=repo))
    assert _resumed_step(fresh) is None
    uninterrupted = _weights(repo)
    for name in after_kill:
        assert after_kill[name].keys() == uninterrupted[name].keys()
        for key, value in after_kill[name].items():
            assert torch.equal(value, uninterrupted[name][key]), (name, key)


#: What the trainer logs at every checkpoint (every optimizer step here): the training ran.
TRAINED = "checkpoint at step "


def _edit_params(repo: Path, edit) -> None:
    params = yaml.safe_load((repo / "params.yaml").read_text())
    edit(params)
    (repo / "params.yaml").write_text(yaml.safe_dump(params, sort_keys=False))


def _kept(repo: Path) -> Path:
    (kept,) = (repo / "checkpoints" / MODEL).iterdir()
    assert (kept / "finished.json").is_file()
    return kept


def _ci_level(repo: Path) -> float:
    return json.loads((repo / "metrics" / f"{MODEL}.json").read_text())["bootstrap"]["ci_level"]


def test_an_evaluation_parameter_alone_scores_again_without_training(repo: Path):
    sh(["git", "checkout", "params.yaml"], repo)
    dvc("repro", f"model@{MODEL}", cwd=repo)  # trained (or up to date after the test above)
    kept = _kept(repo)
    mtime = (kept / "checkpoint.pt").stat().st_mtime_ns
    weights = _weights(repo)
    level = _ci_level(repo)

    # (b) an evaluate: key outside the training's identity: the stage runs, nothing trains
    _edit_params(repo, lambda p: p["evaluate"].update(ci_level=0.5 if level != 0.5 else 0.8))
    scored = dvc("repro", f"model@{MODEL}", cwd=repo)
    text = _output(scored)
    assert f"model@{MODEL}" in ran_stages(scored.stdout), text[-3000:]
    assert TRAINED not in text and "restored from" in text, text[-3000:]
    assert _kept(repo) == kept and (kept / "checkpoint.pt").stat().st_mtime_ns == mtime
    assert _ci_level(repo) != level  # the metrics are of the new parameter
    for name, tensors in _weights(repo).items():
        assert all(torch.equal(v, weights[name][k]) for k, v in tensors.items()), name
    assert json.loads(dvc("status", f"model@{MODEL}", "--json", cwd=repo).stdout or "{}") == {}

    # (c) a training parameter: it trains again, and only the new finished training is kept
    _edit_params(repo, lambda p: p["train"].update(lr=p["train"]["lr"] * 2))
    trained = _output(dvc("repro", f"model@{MODEL}", cwd=repo))
    assert TRAINED in trained and "restored from" not in trained, trained[-3000:]
    retrained = _kept(repo)
    assert retrained != kept and not kept.exists()

    # (d) a damaged kept state (a truncated best.pt) is ignored with a log line, and the model trains
    data = (retrained / "best.pt").read_bytes()
    (retrained / "best.pt").unlink()  # the kept link alone: the DVC output's file is left as it is
    (retrained / "best.pt").write_bytes(data[: len(data) // 2])
    damaged = _output(dvc("repro", "-f", "-s", f"model@{MODEL}", cwd=repo))
    assert "kept finished training in" in damaged and "is ignored" in damaged, damaged[-3000:]
    assert TRAINED in damaged, damaged[-3000:]
    assert (_kept(repo) / "best.pt").read_bytes() == (repo / "models" / MODEL / "best.pt").read_bytes()
    sh(["git", "checkout", "params.yaml"], repo)
