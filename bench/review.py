"""Run review benchmarks: a script, not a test.

On a synthetic run of --frames frames (default 20,000: ten minutes at 32 fps), with the
daemon (simulator camera, FakeBus) in a thread of this process:

1. `GET /api/runs/{id}/log` and then the first frame, cold (the log's file touched first,
   so it is parsed again) and warm (parsed already), with and without gzip: medians; and
   the reader's own work for a cold log (parse, JSON, gzip, as rolle.readers' child
   does it without its CPU share), wall and CPU time, and the plain body unzipped.
2. Scrubbing in the page (headless Chromium): the run view's slider moved across the whole
   run in --scrub-seconds, one step per display frame; frames the page drew per second
   while it moved (nearest cached frames included), and how many were the exact frame.
3. Scoring throughput (the default model, frames decoded, preprocessed and run): the
   page's job path (1 onnxruntime thread, all in one thread) and `rolle score`'s with 2
   threads (2 onnxruntime threads and 2 decoding), on 2 cores; wall-clock frames per
   second, and frames per second of the process's own CPU time (what free cores give).
4. The car's control latency (websocket drive -> PCA9685 write, as bench/control_latency.py
   measures it, 4 viewers in another process) in manual mode, without and with a score job
   running in the daemon, and with six clients (another process) reading the run's log
   over and over (bench/hostile_http.py's readers).

    python bench/review.py [--frames 20000] [--score-frames 2000] [--messages 2000] [--no-browser]
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

import aiohttp
import cv2
import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))
sys.path.insert(0, str(ROOT / "tests"))

from control_latency import (  # noqa: E402
    measure_latency,
    percentile,
    start_daemon_thread,
    start_viewers,
)
from serve import TOKEN  # noqa: E402

from rolle.config import Config  # noqa: E402
from rolle.pipeline.model import SteeringModel  # noqa: E402
from rolle.pipeline.runreader import open_run  # noqa: E402
from rolle.pipeline.runwriter import RunWriter, run_meta  # noqa: E402
from rolle.pipeline.scoring import crop_for, predict  # noqa: E402
from rolle.train.synthetic import road_frame  # noqa: E402

MODEL = ROOT / "models" / "pilotnet.onnx"
RUN_ID = "long"
HEADERS = {"Authorization": f"Bearer {TOKEN}"}


def make_run(data_dir: Path, frames: int, fps: float = 32.0) -> Path:
    """A run of `frames` frames: 64 distinct road pictures (320x240) reused, sinusoidal steering."""
    rng = np.random.default_rng(0)
    jpegs = []
    for k in range(64):
        s = float(np.sin(k / 10))
        ok, jpg = cv2.imencode(".jpg", road_frame(s, rng), [cv2.IMWRITE_JPEG_QUALITY, 90])
        jpegs.append(jpg.tobytes())
    w = RunWriter.create(data_dir, run_meta(Config(), "bench"), fsync=False, run_id=RUN_ID)
    modes = ("manual", "manual", "manual", "takeover", "autonomous")
    for i in range(frames):
        s = float(np.clip(0.8 * np.sin(i / 64), -1, 1))
        mode = modes[(i // 320) % len(modes)]
        w.write_jpeg(
            1.7e9 + i / fps, jpegs[i % 64], s, 0.3, mode, s * 0.9 if mode != "manual" else None
        )
    w.close()
    return w.path


# -- 1. the log and the first frame --


async def log_and_frame(url: str, run_dir: Path, repeats: int) -> dict:
    out = {}
    async with aiohttp.ClientSession() as s:
        for gzip in (True, False):
            enc = {} if gzip else {"Accept-Encoding": "identity"}
            for cold in (True, False):
                log_ms, frame_ms, both_ms, size = [], [], [], 0
                for _ in range(repeats):
                    if cold:
                        os.utime(run_dir / "driving_log.csv")  # a new mtime: parsed again
                    t0 = time.perf_counter()
                    async with s.get(
                        f"{url}/api/runs/{RUN_ID}/log", headers={**HEADERS, **enc}
                    ) as r:
                        body = await r.read()
                        size = int(r.headers.get("Content-Length", len(body)))
                    t1 = time.perf_counter()
                    cols = json.loads(body)
                    async with s.get(
                        f"{url}/api/runs/{RUN_ID}/frames/{cols['frame'][0]}", headers=HEADERS
                    ) as r:
                        await r.read()
                    t2 = time.perf_counter()
                    log_ms.append((t1 - t0) * 1000)
                    frame_ms.append((t2 - t1) * 1000)
                    both_ms.append((t2 - t0) * 1000)
                key = f"{'gzip' if gzip else 'identity'}_{'cold' if cold else 'warm'}"
                out[key] = {
                    "log_ms": statistics.median(log_ms),
                    "first_frame_ms": statistics.median(frame_ms),
                    "both_ms": statistics.median(both_ms),
                    "wire_bytes": size,
                }
    return out


def log_work(run_dir: Path, repeats: int) -> dict:
    """The reader's own work for a cold log, in this thread: wall and CPU time."""
    from rolle.pipeline import review

    def timed(work) -> dict:
        wall, cpu = [], []
        for _ in range(repeats):
            t0, c0 = time.perf_counter(), time.thread_time()
            work()
            wall.append((time.perf_counter() - t0) * 1000)
            cpu.append((time.thread_time() - c0) * 1000)
        return {
            "wall_ms": round(statistics.median(wall), 1),
            "cpu_ms": round(statistics.median(cpu), 1),
        }

    log = review.build_log(run_dir)
    return {
        "parse_json_gzip": timed(lambda: review.build_log(run_dir)),
        "identity_unzip": timed(lambda: sum(len(c) for c in log.chunks(False))),
        "log_mb_in_cache": round(log.nbytes / 2**20, 2),
    }


# -- 2. scrubbing in the page --


async def scrub(url: str, seconds: float) -> dict:
    from browser_helpers import chromium_available, chromium_browser

    if chromium_available():
        return {"skipped": chromium_available()}
    async with chromium_browser() as browser:
        ctx = await browser.new_context(viewport={"width": 1280, "height": 900})
        page = await ctx.new_page()
        await page.goto(f"{url}/?token={TOKEN}")
        await page.wait_for_function(
            "document.getElementById('link').classList.contains('pill-up')"
        )
        t0 = time.perf_counter()
        await page.get_by_role("button", name=f"Open run {RUN_ID}").click()
        await page.wait_for_function(
            "document.querySelector('.rv-frame').dataset.shown >= 1", timeout=30_000
        )
        open_ms = (time.perf_counter() - t0) * 1000
        out = {"open_to_first_frame_ms": round(open_ms)}
        out["drag_right_after_opening"] = await drag(page, seconds, 0.0, 1.0)
        await page.wait_for_timeout(5000)  # the sparse frames across the run arrive meanwhile
        out["drag_5_s_later"] = await drag(page, seconds, 1.0, 0.0)
        await ctx.close()
    return out


# The slider moved once per display frame across the run, as a drag does it (an input event
# each time), by script in the page: Playwright's own mouse moves cost a round trip each,
# which a loaded machine stretches.
DRAG = """async ([seconds, from, to]) => {
  const scrub = document.querySelector('.rv-scrub');
  const canvas = document.querySelector('.rv-frame');
  const view = document.getElementById('runview');
  const max = Number(scrub.max);
  const before = Number(canvas.dataset.shown);
  const exact = new Set();
  let moves = 0;
  const t0 = performance.now();
  await new Promise((done) => {
    const step = (now) => {
      const share = Math.min(1, (now - t0) / (seconds * 1000));
      scrub.value = String(Math.round((from + (to - from) * share) * max));
      scrub.dispatchEvent(new Event('input', { bubbles: true }));
      moves++;
      if (canvas.dataset.frame === view.dataset.cursor) exact.add(canvas.dataset.frame);
      if (share < 1) requestAnimationFrame(step); else done();
    };
    requestAnimationFrame(step);
  });
  const dt = (performance.now() - t0) / 1000;
  return { dt, moves, drawn: Number(canvas.dataset.shown) - before, exact: exact.size };
}"""


async def drag(page, seconds: float, start: float, end: float) -> dict:
    r = await page.evaluate(DRAG, [seconds, start, end])
    return {
        "drag_s": round(r["dt"], 2),
        "slider_moves": r["moves"],
        "frames_drawn": r["drawn"],
        "frames_drawn_per_s": round(r["drawn"] / r["dt"], 1),
        "exact_frames_drawn": r["exact"],
    }


# -- 3. scoring throughput --


def scoring_fps(run_dir: Path, frames: int) -> dict:
    out = {}
    with open_run(run_dir) as run:
        samples = run.samples[:frames]
        for threads in (1, 2):
            model = SteeringModel(MODEL, threads=threads)
            cfg = crop_for(model, run.meta)
            predict(run, samples[:64], model, cfg, workers=threads)  # warm up
            rates, per_cpu_s = [], []
            for _ in range(3):
                t0, c0 = time.perf_counter(), time.process_time()
                predict(run, samples, model, cfg, workers=threads)
                rates.append(len(samples) / (time.perf_counter() - t0))
                per_cpu_s.append(len(samples) / (time.process_time() - c0))
            out[f"threads_{threads}_fps"] = round(statistics.median(rates))
            # On a shared machine wall time counts other people's work too; frames per second
            # of this process's own CPU time is what one free core would give.
            out[f"threads_{threads}_frames_per_cpu_s"] = round(statistics.median(per_cpu_s))
    return out


# -- 4. control latency while a score job runs --


async def start_score(url: str) -> str:
    async with aiohttp.ClientSession() as s:
        async with s.post(
            f"{url}/api/runs/{RUN_ID}/score", json={"model": MODEL.name}, headers=HEADERS
        ) as r:
            body = await r.json()
            assert r.status == 202, body
            return body["job"]


async def job_state(url: str, job: str) -> dict:
    async with aiohttp.ClientSession() as s:
        async with s.get(f"{url}/api/jobs/{job}", headers=HEADERS) as r:
            return await r.json()


def latency_with_viewers(daemon, url: str, messages: int) -> list[float]:
    est = messages * 0.006 + 6
    view = start_viewers(url, 4, est)
    lat = asyncio.run(measure_latency(daemon, messages))
    view.communicate(timeout=est + 30)
    return lat


def summary(lat: list[float]) -> dict:
    return {
        "p50_ms": round(statistics.median(lat), 3),
        "p99_ms": round(percentile(lat, 99), 3),
        "max_ms": round(max(lat), 3),
    }


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--frames", type=int, default=20_000)
    ap.add_argument("--score-frames", type=int, default=2000)
    ap.add_argument("--messages", type=int, default=2000)
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--scrub-seconds", type=float, default=4.0)
    ap.add_argument("--no-browser", action="store_true", help="skip the scrub in Chromium")
    ap.add_argument("--skip-scoring", action="store_true", help="skip the scoring throughput")
    ap.add_argument("--skip-latency", action="store_true", help="skip the control latency")
    args = ap.parse_args()
    results: dict = {"cpus": os.cpu_count()}
    with tempfile.TemporaryDirectory() as tmp:
        data = Path(tmp)
        t0 = time.perf_counter()
        run_dir = make_run(data, args.frames)
        print(
            f"made a {args.frames}-frame run in {time.perf_counter() - t0:.1f} s", file=sys.stderr
        )

        results["log_work_cold"] = log_work(run_dir, args.repeats)
        print(json.dumps({"log_work_cold": results["log_work_cold"]}), file=sys.stderr)
        if not args.skip_scoring:
            results["scoring"] = scoring_fps(run_dir, args.score_frames)
            print(json.dumps({"scoring": results["scoring"]}), file=sys.stderr)

        cfg = Config().replace(
            server={"host": "127.0.0.1", "port": 0, "token": TOKEN},
            record={"data_dir": str(data)},
            camera={"source": "sim", "fps": 32.0},
        )
        daemon, loop, thread = start_daemon_thread(cfg)
        url = f"http://127.0.0.1:{daemon.port}"
        try:
            results["log_and_first_frame"] = asyncio.run(log_and_frame(url, run_dir, args.repeats))
            print(json.dumps({"log": results["log_and_first_frame"]}), file=sys.stderr)
            if not args.no_browser:
                results["scrub"] = asyncio.run(scrub(url, args.scrub_seconds))
                print(json.dumps({"scrub": results["scrub"]}), file=sys.stderr)

            if args.skip_latency:
                return print(json.dumps(results, indent=2))
            results["latency_manual"] = summary(latency_with_viewers(daemon, url, args.messages))
            job = asyncio.run(start_score(url))
            time.sleep(1.0)
            lat = latency_with_viewers(daemon, url, args.messages)
            state = asyncio.run(job_state(url, job))
            results["latency_manual_while_scoring"] = summary(lat) | {
                "job_state_after": state["state"],
                "job_progress_after": state["progress"],
            }
            print(
                json.dumps(
                    {
                        "latency": [
                            results["latency_manual"],
                            results["latency_manual_while_scoring"],
                        ]
                    }
                ),
                file=sys.stderr,
            )
            while state["state"] == "running":
                time.sleep(0.5)
                state = asyncio.run(job_state(url, job))
            results["score_job"] = {k: state.get(k) for k in ("state", "error")} | {
                "frames": (state.get("result") or {}).get("frames"),
            }
            from hostile_http import READERS, Load

            with Load("readers", url, READERS) as readers:
                time.sleep(2.0)
                lat = latency_with_viewers(daemon, url, args.messages)
            results["latency_manual_while_6_read_logs"] = summary(lat) | {
                "readers": readers.result,
            }
            print(json.dumps({"readers": results["latency_manual_while_6_read_logs"]}),
                  file=sys.stderr)  # fmt: skip
        finally:
            loop.call_soon_threadsafe(daemon.request_stop)
            thread.join(15)
    print(json.dumps(results, indent=2))


if __name__ == "__main__":
    main()
