"""What the model's sandbox process costs per frame: a script, not a test.

The autopilot's step three ways, interleaved frame by frame, one frame every 1/32 s as
the camera delivers them (so each way starts from a sleeping worker, as on the car):

- thread: the way before the sandbox, `autopilot_steering` in a thread of this process
  (`OwnThread`), handed over with `run_in_executor`;
- sandbox: `SandboxedModel.steer`, the frame copied into the shared buffer and the
  answer read from the pipe by the event loop;
- echo: the sandbox's round trip with nothing to run (the handshake and the wake-ups).

Also the worker's own time for each frame (preprocess and inference inside the
sandbox), so "sandbox - worker" is the overhead of the process boundary per frame.

    python bench/sandbox.py [--frames 1000] [--model models/pilotnet.onnx]
"""

from __future__ import annotations

import argparse
import asyncio
import json
import statistics
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from rolle.config import PreprocessConfig  # noqa: E402
from rolle.modelstore import BUILTIN_DIR  # noqa: E402
from rolle.pipeline.model import SteeringModel, autopilot_steering  # noqa: E402
from rolle.pipeline.validation_frames import road_frame  # noqa: E402
from rolle.sandbox.client import Limits, SandboxedModel  # noqa: E402
from rolle.threads import OwnThread  # noqa: E402

PERIOD_S = 1 / 32


def _ms(values: list[float]) -> dict:
    s = sorted(values)
    return {
        "p50": round(statistics.median(s), 3),
        "p90": round(s[int(0.9 * (len(s) - 1))], 3),
        "p99": round(s[int(0.99 * (len(s) - 1))], 3),
    }


async def run(frames: int, model_path: Path) -> dict:
    loop = asyncio.get_running_loop()
    image = road_frame()
    crop = PreprocessConfig()
    local = SteeringModel(model_path)
    thread = OwnThread("inference")
    sandboxed = await SandboxedModel.start(model_path, Limits(), crop)
    times: dict[str, list[float]] = {"thread": [], "sandbox": [], "worker": [], "echo": []}
    copy_us: list[float] = []
    try:
        for _ in range(20):  # warm both
            await loop.run_in_executor(thread, autopilot_steering, local, image, crop)
            await sandboxed.steer(image)
        buffer = sandboxed.process.buffer
        for i in range(frames):
            for way in ("thread", "sandbox", "echo") if i % 2 else ("echo", "sandbox", "thread"):
                await asyncio.sleep(PERIOD_S)
                t = time.perf_counter()
                if way == "thread":
                    await loop.run_in_executor(thread, autopilot_steering, local, image, crop)
                elif way == "sandbox":
                    await sandboxed.steer(image)
                    times["worker"].append(sandboxed.last_ms)
                else:
                    await sandboxed.echo()
                times[way].append((time.perf_counter() - t) * 1000.0)
            t = time.perf_counter()
            buffer.put(image)
            copy_us.append((time.perf_counter() - t) * 1e6)
    finally:
        sandboxed.close()
        thread.shutdown()
    overhead = [s - w for s, w in zip(times["sandbox"], times["worker"], strict=True)]
    return {
        "frames": frames,
        "model": model_path.name,
        **{f"{k}_ms": _ms(v) for k, v in times.items()},
        "sandbox_minus_worker_ms": _ms(overhead),
        "frame_copy_us_p50": round(statistics.median(copy_us), 1),
        "sandbox_over_thread_p50": round(
            statistics.median(times["sandbox"]) / statistics.median(times["thread"]), 3
        ),
    }


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--frames", type=int, default=1000)
    ap.add_argument("--model", type=Path, default=BUILTIN_DIR / "pilotnet.onnx")
    args = ap.parse_args()
    print(json.dumps(asyncio.run(run(args.frames, args.model))), flush=True)


if __name__ == "__main__":
    main()
