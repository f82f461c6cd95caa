"""A training job from the page against `rolle train` on the same data; prints medians.

    python bench/train_job.py [--rounds 3] [--samples 3200] [--frames 400] [--latency-rounds 3]
        [--messages 1000] [--skip-throughput] [--sender-process] [--autonomous]

A and B interleaved, `--rounds` times each, on the same synthetic runs and recipe
(1 epoch of `--samples` augmented samples, batch 64, no evaluation):
  A. `python -m rolle train ... --progress FILE` from a shell, at normal priority;
  B. `POST /api/train` on a simulator daemon running in this process (the camera, the
     drive loop and the web server live), the child at the background priority (nice 10
     beside a real-time control loop, else SCHED_IDLE: rolle/realtime.py).
Each reports the epoch's samples/s as `rolle train` measures it (its progress line).
Then the car's control latency (websocket `drive` -> PCA9685 write, 4 viewers in another
process, as bench/control_latency.py measures it, the daemon in its own thread) with no
job, and while a training job runs, `--latency-rounds` times each, interleaved. With
`--autonomous`, takeover drives while the model drives, and the model's inference time
(telemetry `inference_ms`) on every frame.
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
sys.path.insert(0, str(ROOT / "bench"))

from control_latency import TOKEN as LATENCY_TOKEN  # noqa: E402
from control_latency import (  # noqa: E402
    measure_latency,
    measure_latency_from_process,
    percentile,
    start_daemon_thread,
    start_viewers,
)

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


def latency_round(
    daemon,
    url: str,
    messages: int,
    run_ids: list[str] | None,
    sender_process: bool = False,
    autonomous: bool = False,
) -> dict:
    """Control latency with 4 viewers; with `run_ids`, while a training job on them runs
    (started first, measured once it trains, cancelled after). With `autonomous`, takeover
    drives while the model drives, and the model's inference time on every frame."""
    import aiohttp

    headers = {"Authorization": f"Bearer {LATENCY_TOKEN}"}

    async def job_call(method: str, path: str, body=None) -> dict:
        async with aiohttp.ClientSession() as s:
            async with s.request(method, url + path, json=body, headers=headers) as r:
                return await r.json()

    job = None
    if run_ids:
        body = {"runs": run_ids, "epochs": 1, "samples_per_epoch": 10**6, "evaluate": False}
        deadline = time.monotonic() + 30
        while "job" not in (answer := asyncio.run(job_call("POST", "/api/train", body))):
            # busy while the last round's job ends or the car leaves autonomous mode
            if answer.get("code") != "busy" or time.monotonic() > deadline:
                raise SystemExit(f"the training job was refused: {answer}")
            time.sleep(0.3)
        job = answer["job"]
        deadline = time.monotonic() + 120
        while asyncio.run(job_call("GET", f"/api/jobs/{job}")).get("stage") != "training":
            if time.monotonic() > deadline:
                raise SystemExit("the training job did not start training within 120 s")
            time.sleep(0.3)
    est = messages * (0.11 if sender_process else 0.006) + 6
    view = start_viewers(url, 4, est)
    inference: list[float] = []
    try:
        if autonomous:
            lat = asyncio.run(measure_latency(daemon, messages, True, inference))
        elif sender_process:
            lat = measure_latency_from_process(daemon, messages, 10.0)
        else:
            lat = asyncio.run(measure_latency(daemon, messages))
    finally:
        view.communicate(timeout=est + 30)
        if job:
            state = asyncio.run(job_call("GET", f"/api/jobs/{job}"))
            asyncio.run(job_call("DELETE", f"/api/jobs/{job}"))
            if state["state"] != "running":
                raise SystemExit(f"the training job ended {state['state']} while measured")
    out = {"p50_ms": float(np.median(lat)), "p99_ms": percentile(lat, 99)}
    if inference:
        out |= {"inference_p50_ms": float(np.median(inference))}
        out |= {"inference_p99_ms": percentile(inference, 99)}
    return out


def latency_phase(args) -> dict:
    from rolle.config import Config

    with tempfile.TemporaryDirectory() as tmp_name:
        data = Path(tmp_name) / "data"
        ids = [
            write_road_run(data, args.frames, seed=i, run_id=f"lat-{i}").path.name for i in range(3)
        ]
        cfg = Config().replace(
            server={"host": "127.0.0.1", "port": 0, "token": LATENCY_TOKEN},
            record={"data_dir": str(data)},
            camera={"source": "sim"},
        )
        daemon, loop, thread = start_daemon_thread(cfg)
        url = f"http://127.0.0.1:{daemon.port}"
        kinds = {"no_job": None, "training": ids}
        rounds: dict[str, list[dict]] = {k: [] for k in kinds}
        try:
            for i in range(args.latency_rounds):
                for kind, run_ids in kinds.items():
                    rounds[kind].append(
                        latency_round(
                            daemon, url, args.messages, run_ids, args.sender_process,
                            args.autonomous,
                        )
                    )  # fmt: skip
                print(
                    f"latency round {i + 1}: "
                    + "; ".join(f"{k} {describe(r[-1])}" for k, r in rounds.items()),
                    flush=True,
                )
        finally:
            loop.call_soon_threadsafe(daemon.request_stop)
            thread.join(30)
            daemon.hw.close()

    def med(runs: list[dict], key: str) -> float:
        return round(float(np.median([r[key] for r in runs])), 3)

    out = {k: {q: med(v, q) for q in v[0]} for k, v in rounds.items()}
    print(
        f"{'takeover drives in autonomous mode' if args.autonomous else 'control latency'}, "
        f"medians of {args.latency_rounds} rounds: "
        + "; ".join(f"{k} {describe(v)}" for k, v in out.items())
    )
    return out


def describe(r: dict) -> str:
    text = f"p50 {r['p50_ms']:.2f} ms, p99 {r['p99_ms']:.2f} ms"
    if "inference_p99_ms" in r:
        text += f" (inference p50 {r['inference_p50_ms']:.2f}, p99 {r['inference_p99_ms']:.2f} ms)"
    return text


def main() -> int:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--rounds", type=int, default=3, help="A/B pairs (default 3)")
    ap.add_argument("--samples", type=int, default=3200, help="samples in the one epoch")
    ap.add_argument("--frames", type=int, default=400, help="frames in each of 3 runs")
    ap.add_argument("--peak-gflops", type=float, default=190.0, help="the CPU's FP32 peak")
    ap.add_argument("--messages", type=int, default=1000, help="drives per latency round")
    ap.add_argument("--latency-rounds", type=int, default=3, help="0: no latency phase")
    ap.add_argument(
        "--sender-process",
        action="store_true",
        help="the drives from a client process of their own at 10 Hz (bench/control_latency.py's)",
    )
    ap.add_argument("--skip-throughput", action="store_true", help="the latency phase only")
    ap.add_argument(
        "--autonomous",
        action="store_true",
        help="latency of takeover drives and the model's inference while it drives itself",
    )
    args = ap.parse_args()
    started = time.monotonic()
    code = 0 if args.skip_throughput else asyncio.run(main_async(args))
    if code == 0 and args.latency_rounds > 0:
        print(json.dumps({"latency": latency_phase(args)}))
    print(f"({time.monotonic() - started:.0f} s in all)")
    return code


if __name__ == "__main__":
    raise SystemExit(main())
