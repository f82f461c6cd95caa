"""A daemon's training child ends with the daemon, even one that is SIGKILLed: before,
the `rolle train` of a killed daemon (a trainer killed mid-job) trained on for good."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from rolle import parentdeath, realtime
from rolle.train.synthetic import write_road_run

pytest.importorskip("torch")


def _state(pid: int) -> str | None:
    """The process's state letter, or None once it is gone."""
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (FileNotFoundError, ProcessLookupError):
        return None


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="PR_SET_PDEATHSIG is Linux's")
def test_a_training_child_dies_with_its_sigkilled_parent(tmp_path):
    run = write_road_run(tmp_path, 150, seed=3, run_id="road")
    argv = [sys.executable, "-m", "rolle", "train", str(tmp_path / "runs" / run.id),
            "--out", str(tmp_path / "m.onnx"), "--epochs", "50", "--batch", "32"]  # fmt: skip
    # A stand-in daemon: starts the child as training jobs do, says its pid, then waits.
    parent_code = (
        "import json, subprocess, sys, time\n"
        "from rolle import parentdeath\n"
        f"p = subprocess.Popen({argv!r}, env=parentdeath.child_env(),\n"
        "    stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)\n"
        "print(json.dumps(p.pid), flush=True)\n"
        "time.sleep(600)\n"
    )
    parent = subprocess.Popen([sys.executable, "-c", parent_code], stdout=subprocess.PIPE)
    try:
        child = json.loads(parent.stdout.readline())
        deadline = time.monotonic() + 60
        while (Path(f"/proc/{child}/cmdline").read_bytes().count(b"train") == 0
               and time.monotonic() < deadline):  # fmt: skip
            time.sleep(0.05)
        time.sleep(1.0)  # past `rolle train`'s first line, where it asks to die with us
        assert _state(child) not in (None, "Z"), "the child should be training"
        parent.send_signal(signal.SIGKILL)
        parent.wait()
        deadline = time.monotonic() + 20
        while _state(child) not in (None, "Z") and time.monotonic() < deadline:
            time.sleep(0.05)
        assert _state(child) in (None, "Z"), "the training outlived its killed parent"
    finally:
        parent.kill()
        parent.wait()
        try:
            os.kill(child, signal.SIGKILL)
        except (ProcessLookupError, UnboundLocalError, NameError):
            pass


def test_a_child_whose_parent_is_already_gone_exits_at_once():
    code = "from rolle import parentdeath; parentdeath.die_with_parent(1); print('alive')"
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert done.returncode == 1 and "alive" not in done.stdout


def test_child_env_names_this_process():
    assert parentdeath.child_env({})[parentdeath.ENV] == str(os.getpid())


PRIORITY = "from rolle import parentdeath; import os; parentdeath.from_env(); "
PRIORITY += "print(os.sched_getscheduler(0), os.nice(0))"


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="SCHED_IDLE is Linux's")
@pytest.mark.parametrize(
    ("background", "loop_realtime", "expected"),
    [
        (True, False, (os.SCHED_IDLE, 0)),  # the lowest there is, beside a normal loop
        (True, True, (os.SCHED_OTHER, 10)),  # beside a real-time loop: below the car, not starved
        (False, True, (os.SCHED_OTHER, 0)),
        (False, False, (os.SCHED_OTHER, 0)),
    ],
)
def test_a_background_child_takes_the_priority_its_parent_chose_and_others_keep_theirs(
    monkeypatch, background, loop_realtime, expected
):
    monkeypatch.setattr(realtime, "held", lambda: loop_realtime)
    env = parentdeath.child_env(background=background)
    out = subprocess.run([sys.executable, "-c", PRIORITY], env=env, capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    policy, nice = map(int, out.stdout.split())
    assert (policy, nice if policy != os.SCHED_IDLE else 0) == expected


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="niceness is per process here")
def test_a_child_already_niced_lower_stays_there():
    env = {**os.environ, parentdeath.NICE_ENV: "10"}
    code = "import os; os.nice(15); " + PRIORITY
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == [str(os.SCHED_OTHER), "15"]
