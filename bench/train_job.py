"""A training job from the page against `rolle train` on the same data; prints medians.

    python bench/train_job.py [--rounds 3] [--samples 3200] [--frames 400]

A and B interleaved, `--rounds` times each, on the same synthetic runs and recipe
(1 epoch of `--samples` augmented samples, batch 64, no evaluation):
  A. `python -m rolle train ... --progress FILE` from a shell, at normal priority;
  B. `POST /api/train` on a simulator daemon running in this process (the camera, the
     drive loop and the web server live), the child at nice 19.
Each reports the epoch's samples/s as `rolle train` measures it (its progress line).
Also the fraction of the CPU's FP32 peak the training uses: PilotNet is about 27 M
multiply-adds forward per sample, training about 3x that (forward, and backward for
inputs and weights), 2 FLOP each; --peak-gflops (default 190, this machine's AVX2 FP32
on both cores). On the shared machine the figures are noisy: compare the ratio.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from rolle.train.feed import read_new  # noqa: E402
from rolle.train.synthetic import write_road_run  # noqa: E402

MACS_FORWARD = 27e6
TOKEN = "bench-token"


def epoch_rate(progress: Path) -> float:
    lines, _ = read_new(progress, 0)
    return [ln for ln in lines if ln.get("stage") == "epoch"][-1]["samples_per_s"]


def cli_round(runs: list[Path], tmp: Path, samples: int, i: int) -> float:
    out, progress = tmp / f"cli-{i}.onnx", tmp / f"cli-{i}.jsonl"
    argv = [sys.executable, "-m", "rolle", "train", *map(str, runs), "--out", str(out)]
    argv += ["--epochs", "1", "--samples-per-epoch", str(samples), "--progress", str(progress)]
    subprocess.run(argv, check=True, capture_output=True)
    return epoch_rate(progress)


async def job_round(d, session, run_ids: list[str], samples: int) -> float:
    headers = {"Authorization": f"Bearer {TOKEN}"}
    body = {"runs": run_ids, "epochs": 1, "samples_per_epoch": samples, "evaluate": False}
    async with session.post(f"{d}/api/train", json=body, headers=headers) as r:
        job = (await r.json())["job"]
    while True:
        async with session.get(f"{d}/api/jobs/{job}", headers=headers) as r:
            state = await r.json()
        if state["state"] != "running":
            break
        await asyncio.sleep(0.2)
    if state["state"] != "done":
        raise SystemExit(f"the job ended {state['state']}: {state.get('error')}")
    history = [p for p in state["history"] if p[2] is not None]
    assert history, state
    return state["samples_per_s"]


async def main_async(args) -> int:
    import aiohttp

    from rolle.config import Config
    from rolle.daemon import Daemon
    from rolle.hardware import build

    with tempfile.TemporaryDirectory() as tmp_name:
        tmp = Path(tmp_name)
        data = tmp / "data"
        runs = [
            write_road_run(data, args.frames, seed=i, run_id=f"bench-{i}").path for i in range(3)
        ]
        cfg = Config().replace(
            server={"host": "127.0.0.1", "port": 0, "token": TOKEN},
            record={"data_dir": str(data)},
            camera={"source": "sim"},
        )
        hw = build(cfg)
        daemon = Daemon(cfg, hw, config_path=data / "rolle.toml")
        started = asyncio.get_running_loop().create_future()
        task = asyncio.create_task(daemon.run(started))
        await asyncio.wait_for(started, 30)
        url = f"http://127.0.0.1:{daemon.port}"
        cli, job = [], []
        try:
            async with aiohttp.ClientSession() as session:
                for i in range(args.rounds):
                    cli.append(await asyncio.to_thread(cli_round, runs, tmp, args.samples, i))
                    job.append(await job_round(url, session, [r.name for r in runs], args.samples))
                    print(f"round {i + 1}: rolle train {cli[-1]:.0f} samples/s, job {job[-1]:.0f}")
        finally:
            daemon.request_stop()
            await asyncio.wait_for(task, 30)
            hw.close()
    a, b = float(np.median(cli)), float(np.median(job))
    flops = b * 3 * MACS_FORWARD * 2
    print(f"rolle train: median {a:.0f} samples/s; training job: median {b:.0f} samples/s")
    print(f"job / rolle train: {b / a:.3f}")
    print(
        f"the job's training: {flops / 1e9:.1f} GFLOP/s, {flops / (args.peak_gflops * 1e9):.1%} "
        f"of {args.peak_gflops:g} GFLOP/s FP32 peak"
    )
    print(json.dumps({"cli": cli, "job": job, "ratio": b / a}))
    return 0


def main() -> int:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--rounds", type=int, default=3, help="A/B pairs (default 3)")
    ap.add_argument("--samples", type=int, default=3200, help="samples in the one epoch")
    ap.add_argument("--frames", type=int, default=400, help="frames in each of 3 runs")
    ap.add_argument("--peak-gflops", type=float, default=190.0, help="the CPU's FP32 peak")
    started = time.monotonic()
    code = asyncio.run(main_async(ap.parse_args()))
    print(f"({time.monotonic() - started:.0f} s in all)")
    return code


if __name__ == "__main__":
    raise SystemExit(main())
