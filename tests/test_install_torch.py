"""scripts/install_torch.py: PyTorch's CPU build, or a clear stop, never CUDA by surprise.

pip runs for real, with no config file and a folder of tiny stand-in torch wheels as
its only index (one a `+cpu` build, one needing CUDA libraries as PyPI's Linux build
does); PyTorch's CPU index is a local server, one that never answers, or nothing at all.
`--print` shows the install command instead of running it, so nothing is installed.
"""

from __future__ import annotations

import http.server
import os
import socket
import subprocess
import sys
import threading
import zipfile
from pathlib import Path

SCRIPT = Path(__file__).resolve().parents[1] / "scripts" / "install_torch.py"
NOWHERE = "http://127.0.0.1:9/whl/cpu"  # the discard port: refused at once


def wheel(folder: Path, version: str, requires: tuple[str, ...] = ()) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    tag = version.replace("+", "_")  # a wheel's file name escapes nothing else here
    dist = f"torch-{tag}.dist-info"
    meta = "Metadata-Version: 2.1\nName: torch\nVersion: " + version + "\n"
    meta += "".join(f"Requires-Dist: {r}\n" for r in requires)
    name = folder / f"torch-{version}-py3-none-any.whl"
    with zipfile.ZipFile(name, "w") as z:
        z.writestr(f"{dist}/METADATA", meta)
        z.writestr(
            f"{dist}/WHEEL", "Wheel-Version: 1.0\nRoot-Is-Purelib: true\nTag: py3-none-any\n"
        )
        z.writestr(f"{dist}/RECORD", "")


def run(index: Path, cpu_index: str = NOWHERE, timeout: float = 2.0, **env_extra):
    env = {k: v for k, v in os.environ.items() if not k.startswith("PIP_")}
    env.pop("ROLLE_TORCH_CUDA", None)
    env.update(PIP_CONFIG_FILE=os.devnull, PIP_NO_INDEX="1", PIP_FIND_LINKS=str(index), **env_extra)
    return subprocess.run(
        [sys.executable, str(SCRIPT), "--print", "--cpu-index", cpu_index, "--timeout", str(timeout)],
        capture_output=True, text=True, env=env, timeout=300,
    )  # fmt: skip


def test_unreachable_cpu_index_takes_a_cpu_build_from_the_configured_index(tmp_path):
    wheel(tmp_path / "index", "2.13.0+cpu")
    done = run(tmp_path / "index")
    assert done.returncode == 0, done.stderr
    first, command = done.stdout.strip().splitlines()
    assert first.startswith(f"PyTorch's CPU index ({NOWHERE}) did not answer within 2 s")
    assert command.endswith("install --quiet --disable-pip-version-check torch==2.13.0")


def test_the_cuda_build_is_never_taken_silently(tmp_path):
    wheel(
        tmp_path / "index", "2.13.0", ("nvidia-cublas-cu12==12.4.5.8; platform_system == 'Linux'",)
    )
    done = run(tmp_path / "index")
    assert done.returncode == 2
    (line,) = done.stderr.strip().splitlines()
    assert "stopped: the configured index would install a CUDA build" in line
    assert "torch 2.13.0 needs nvidia-cublas-cu12==12.4.5.8" in line
    assert "--index-url https://download.pytorch.org/whl/cpu" in line
    assert "install" not in done.stdout.split("\n", 1)[1]  # no install command was printed


def test_a_cuda_local_version_is_a_cuda_build_too(tmp_path):
    wheel(tmp_path / "index", "2.13.0+cu126")
    done = run(tmp_path / "index")
    assert done.returncode == 2 and "torch 2.13.0+cu126" in done.stderr


def test_rolle_torch_cuda_takes_the_cuda_build_when_asked(tmp_path):
    wheel(tmp_path / "index", "2.13.0", ("nvidia-cudnn-cu12==9.1",))
    done = run(tmp_path / "index", ROLLE_TORCH_CUDA="1")
    assert done.returncode == 0
    assert done.stdout.strip().endswith("torch==2.13.0")


def test_no_torch_anywhere_is_a_stop_with_the_cpu_command(tmp_path):
    (tmp_path / "index").mkdir()
    done = run(tmp_path / "index")
    assert done.returncode == 2
    assert "--index-url https://download.pytorch.org/whl/cpu" in done.stderr


def test_a_reachable_cpu_index_is_used(tmp_path):
    (tmp_path / "site" / "whl" / "cpu" / "torch").mkdir(parents=True)
    (tmp_path / "site" / "whl" / "cpu" / "torch" / "index.html").write_text("<html></html>")

    class Quiet(http.server.SimpleHTTPRequestHandler):
        def __init__(self, *a, **k):
            super().__init__(*a, directory=str(tmp_path / "site"), **k)

        def log_message(self, *args):
            pass

    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), Quiet)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    try:
        url = f"http://127.0.0.1:{server.server_port}/whl/cpu"
        done = run(tmp_path, cpu_index=url)
    finally:
        server.shutdown()
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip().endswith(f"torch==2.13.0 --index-url {url}")


def test_an_index_that_never_answers_is_given_up_on_after_the_timeout(tmp_path):
    wheel(tmp_path / "index", "2.13.0+cpu")
    silent = socket.socket()
    silent.bind(("127.0.0.1", 0))
    silent.listen()  # accepts, never answers
    try:
        url = f"http://127.0.0.1:{silent.getsockname()[1]}/whl/cpu"
        done = run(tmp_path / "index", cpu_index=url, timeout=1.0)
    finally:
        silent.close()
    assert done.returncode == 0, done.stderr
    assert "did not answer within 1 s" in done.stdout
