"""Warm start (``m3tr.warm``): a script handed to the warm server runs as ``python script.py``
would (arguments, working directory, environment, standard streams, exit status), signals
reach it, killing the script kills its run, and a changed m3tr module or the switch turns it off.

Each test module's server lives in its own folder (``M3TR_WARM_DIR``), apart from the one the
stages of other tests start."""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from conftest import REPO
from m3tr import warm

SCRIPT = """\
import sys
warm_already = "torch" in sys.modules  # imported by the server: this run is a fork of it
from m3tr.warm import hand_over

hand_over(__name__)
import json, os, time
info = {"warm": warm_already, "pid": os.getpid(), "argv": sys.argv[1:], "cwd": os.getcwd(),
        "var": os.environ.get("WARM_TEST_VAR"), "path0": sys.path[0], "stdin": None}
if "--stdin" in sys.argv:
    info["stdin"] = sys.stdin.read()
print(json.dumps(info), flush=True)
if "--sleep" in sys.argv:
    time.sleep(60)
if "--exit" in sys.argv:
    raise SystemExit(int(sys.argv[sys.argv.index("--exit") + 1]))
if "--raise" in sys.argv:
    raise ValueError("a bad value in the stage")
"""


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    """The script, an environment whose warm server lives in a folder of its own, and that
    server started (by a first, cold run) and ready."""
    root = tmp_path_factory.mktemp("warm")
    (root / "scripts").mkdir()
    script = root / "scripts" / "stage.py"
    script.write_text(SCRIPT)
    env = {**os.environ, warm.ENV_DIR: str(root / "sock"), "PYTHONPATH": str(REPO), warm.ENV_IDLE: "120"}
    env.pop(warm.ENV_SWITCH, None)
    for key in ("RANK", "LOCAL_RANK", "TORCHELASTIC_RUN_ID"):
        env.pop(key, None)
    first = run(script, env)
    assert first.returncode == 0 and json.loads(first.stdout)["warm"] is False
    deadline = time.time() + 120
    while time.time() < deadline and "warm server" not in _log(root):
        time.sleep(0.2)
    assert "warm server" in _log(root), _log(root)
    yield script, env, root
    for pid in _server_pids(root):
        with contextlib.suppress(ProcessLookupError):  # a server that stepped aside has exited
            os.kill(pid, signal.SIGTERM)


def _log(root: Path) -> str:
    log = root / "sock" / "server.log"
    return log.read_text() if log.is_file() else ""


def _server_pids(root: Path) -> list[int]:
    return [int(line.split()[2]) for line in _log(root).splitlines() if line.startswith("warm server ")]


def run(script: Path, env: dict, *args: str, cwd: Path | None = None, stdin: str | None = None):
    return subprocess.run([sys.executable, str(script), *args], env=env, cwd=cwd or script.parent.parent,
                          input=stdin, capture_output=True, text=True, timeout=120)


def test_a_script_runs_warm_as_it_would_run_itself(setup, tmp_path):
    script, env, _ = setup
    proc = run(script, {**env, "WARM_TEST_VAR": "x y"}, "a", "--stdin", "b c", cwd=tmp_path, stdin="from stdin\n")
    assert proc.returncode == 0, proc.stderr
    info = json.loads(proc.stdout)
    assert info["warm"] is True
    assert info["argv"] == ["a", "--stdin", "b c"]
    assert info["cwd"] == str(tmp_path)
    assert info["var"] == "x y"
    assert info["path0"] == str(script.parent)
    assert info["stdin"] == "from stdin\n"
    assert info["pid"] != os.getpid()


def test_exit_status_and_traceback_come_back(setup):
    script, env, _ = setup
    assert run(script, env, "--exit", "3").returncode == 3
    proc = run(script, env, "--raise")
    assert proc.returncode == 1
    assert json.loads(proc.stdout.splitlines()[0])["warm"] is True
    assert proc.stderr.strip().endswith("ValueError: a bad value in the stage")


@pytest.mark.parametrize("sig, status", [(signal.SIGTERM, 128 + signal.SIGTERM), (signal.SIGINT, 128 + signal.SIGINT)])
def test_signals_reach_the_run(setup, sig, status):
    script, env, _ = setup
    proc = subprocess.Popen([sys.executable, str(script), "--sleep"], env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    info = json.loads(proc.stdout.readline())
    assert info["warm"] is True
    proc.send_signal(sig)
    assert proc.wait(timeout=30) == status
    assert _gone(info["pid"])


def test_killing_the_script_kills_its_run(setup):
    """``kill -9`` of a stage (a killed ``dvc repro``) ends the forked run too."""
    script, env, _ = setup
    proc = subprocess.Popen([sys.executable, str(script), "--sleep"], env=env, stdout=subprocess.PIPE, text=True)
    info = json.loads(proc.stdout.readline())
    assert info["warm"] is True and not _gone(info["pid"], within_s=0.2)
    proc.kill()
    proc.wait(timeout=30)
    assert _gone(info["pid"])


def _gone(pid: int, within_s: float = 10.0) -> bool:
    deadline = time.time() + within_s
    while time.time() < deadline:
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            return True
        time.sleep(0.05)
    return False


def test_the_switch_and_torchrun_run_the_script_itself(setup):
    script, env, _ = setup
    for extra in ({warm.ENV_SWITCH: "0"}, {"RANK": "0"}):
        proc = run(script, {**env, **extra})
        assert proc.returncode == 0 and json.loads(proc.stdout)["warm"] is False, extra


def test_a_changed_module_makes_the_server_step_aside(setup):
    """After an m3tr module the server imported changes on disk, the next script runs itself
    (never the old code) and the old server exits; a new one takes over."""
    script, env, root = setup
    old = _server_pids(root)[-1]
    module = REPO / "m3tr" / "warm.py"
    stat = module.stat()
    os.utime(module, ns=(stat.st_atime_ns, stat.st_mtime_ns + 1_000_000_000))
    try:
        proc = run(script, env)
        assert proc.returncode == 0 and json.loads(proc.stdout)["warm"] is False
        assert _gone(old)
    finally:
        os.utime(module, ns=(stat.st_atime_ns, stat.st_mtime_ns))
