"""PyTorch's CPU build for the training tests, never the multi-GB CUDA build by surprise.

    python scripts/install_torch.py [--print] [--cpu-index URL] [--timeout S]

Run by scripts/test.sh with the venv's python when torch is not installed yet. If
PyTorch's own CPU index answers within --timeout seconds, torch comes from there. If
not, one line says so, and pip is asked (a dry run) what torch the configured index
would give: a CPU build (a `+cpu` version, or no CUDA libraries among its requirements,
as on macOS and Windows, or a machine whose index keeps a CPU wheel) is installed; a
CUDA build stops the script with the command that gets the CPU build. Set
ROLLE_TORCH_CUDA=1 to take the CUDA build anyway. `--print` prints the install command
instead of running it (the tests use it). Exit 0: installed (or printed); 2: stopped.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import urllib.request
from pathlib import Path

TORCH = "torch==2.13.0"
CPU_INDEX = "https://download.pytorch.org/whl/cpu"
CUDA_MARKERS = ("nvidia-", "cuda", "triton")


def reachable(url: str, timeout: float) -> bool:
    try:
        with urllib.request.urlopen(url, timeout=timeout):
            return True
    except (OSError, ValueError):
        return False


def cuda_in(report: dict) -> str | None:
    """What makes pip's planned torch a CUDA build, or None for a CPU build."""
    for item in report.get("install", []):
        meta = item.get("metadata", {})
        if meta.get("name", "").lower() != "torch":
            continue
        version = meta.get("version", "")
        local = version.partition("+")[2]
        if local:
            return None if local.startswith("cpu") else f"torch {version}"
        needs = [r for r in meta.get("requires_dist") or [] if r.lower().startswith(CUDA_MARKERS)]
        return f"torch {version} needs {needs[0].split(';')[0].strip()}" if needs else None
    return "pip found no torch to install"


def planned(pip: list[str]) -> dict | None:
    """pip's report of what `pip install torch` would take from the configured index."""
    with tempfile.TemporaryDirectory() as tmp:
        report = Path(tmp) / "report.json"
        done = subprocess.run(
            [*pip, "--dry-run", "--no-deps", "--ignore-installed", "--report", str(report), TORCH],
            capture_output=True,
            text=True,
        )
        if done.returncode != 0 or not report.exists():
            print(done.stderr.strip()[-2000:], file=sys.stderr)
            return None
        return json.loads(report.read_text())


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--print", action="store_true", help="print the install command, run nothing")
    ap.add_argument("--cpu-index", default=CPU_INDEX)
    ap.add_argument("--timeout", type=float, default=5.0)
    args = ap.parse_args(argv)
    pip = [sys.executable, "-m", "pip", "install", "--quiet", "--disable-pip-version-check"]
    if reachable(f"{args.cpu_index.rstrip('/')}/torch/", args.timeout):
        command = [*pip, TORCH, "--index-url", args.cpu_index]
    else:
        print(
            f"PyTorch's CPU index ({args.cpu_index}) did not answer within {args.timeout:g} s: "
            "asking the configured index for a CPU build of torch"
        )
        report = planned(pip)
        cuda = "pip could not resolve torch" if report is None else cuda_in(report)
        if cuda and os.environ.get("ROLLE_TORCH_CUDA") != "1":
            print(
                f"stopped: the configured index would install a CUDA build ({cuda}), several GB. "
                f"Get the CPU build, then run this again: {sys.executable} -m pip install "
                f"'{TORCH}' --index-url {CPU_INDEX} (from a network that reaches it, or with "
                "the wheel downloaded from there: pip install ./torch-...+cpu-....whl); or set "
                "ROLLE_TORCH_CUDA=1 to take the CUDA build",
                file=sys.stderr,
            )
            return 2
        command = [*pip, TORCH]
    if args.print:
        print(" ".join(command))
        return 0
    return subprocess.run(command).returncode


if __name__ == "__main__":
    sys.exit(main())
