"""The car's own threads: calls run in order in one thread, and a stuck one never holds the exit."""

import asyncio
import subprocess
import sys
import threading

import pytest

from rolle.threads import OwnThread


async def test_calls_run_in_order_in_one_named_thread():
    ex = OwnThread("worker")
    loop = asyncio.get_running_loop()
    names = await asyncio.gather(
        *(loop.run_in_executor(ex, lambda: threading.current_thread().name) for _ in range(5))
    )
    assert names == ["worker"] * 5
    with pytest.raises(ZeroDivisionError):
        await loop.run_in_executor(ex, lambda: 1 / 0)
    ex.shutdown()
    assert not ex.alive
    with pytest.raises(RuntimeError):
        ex.submit(print)


def test_a_call_that_never_returns_does_not_keep_the_process_alive():
    code = (
        "import threading, time\n"
        "from rolle.threads import OwnThread\n"
        "ex = OwnThread('stuck')\n"
        "ex.submit(threading.Event().wait)\n"
        "time.sleep(0.1)\n"
        "print('bye')\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=20)
    assert out.returncode == 0 and out.stdout.strip() == "bye"


def test_join_waits_for_the_running_call_but_only_as_long_as_asked():
    ex = OwnThread("busy")
    release = threading.Event()
    ex.submit(release.wait)
    ex.shutdown(wait=False)
    assert ex.join(0.05) is False and ex.alive  # a stuck call: join gives up
    release.set()
    assert ex.join(5.0) is True and not ex.alive


def test_a_process_that_joins_its_thread_in_opencv_exits_cleanly():
    # Exiting while a daemon thread is inside an OpenCV call aborts the interpreter
    # ("terminate called without an active exception", exit 134) on most runs; the daemon
    # joins its camera and JPEG threads for a moment before it returns, as this does.
    code = (
        "import time, cv2, numpy as np\n"
        "from rolle.threads import OwnThread\n"
        "big = np.zeros((2000, 2000, 3), np.uint8)\n"
        "ex = OwnThread('camera')\n"
        "ex.submit(lambda: [cv2.GaussianBlur(big, (31, 31), 0) for _ in range(20)])\n"
        "time.sleep(0.1)\n"
        "ex.shutdown(wait=False)\n"
        "print(ex.join(60.0))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=90)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "True"


async def test_a_stopping_daemon_waits_a_moment_for_its_camera_thread(start_daemon):
    async with start_daemon() as d:
        camera = d.daemon._camera_thread
        camera.submit(threading.Event().wait, 1.0)  # a world still being built, say
        d.daemon.request_stop()
        await asyncio.wait_for(d.task, 15)
        assert not camera.alive  # the call finished before the daemon returned
