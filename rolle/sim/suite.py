"""`rolle eval --suite`: every track under every condition a real car meets, in parallel
processes, as one table.

Each cell is one `rolle eval` drive with the config changed for its condition (later
latency, dusk, harsh shadows moving in the wind, long exposures, tile styles no
training world has, the camera mounted a little differently, a faster throttle). The
expert drives each track under the conditions that change what it does (latency and
throttle) for the reference lap time. The worlds' seed defaults to one that no
training run used (the default model's runs use seeds below 1000).
"""

from __future__ import annotations

import concurrent.futures
import json
import multiprocessing
import os
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from rolle.config import Config
from rolle.errors import UserError
from rolle.sim.track import load_track, shipped_tracks

DEFAULT_SEED = 9000
PASS_AUTONOMY = 98.0


@dataclass(frozen=True)
class Condition:
    name: str
    changes: Callable[[Config], dict]  # config sections to replace, given the base config
    moves_the_expert: bool = False  # the expert does not see the camera: most leave it alone


CONDITIONS = [
    Condition("nominal", lambda c: {}),
    Condition("latency +100 ms", lambda c: {"sim": {"latency_s": c.sim.latency_s + 0.1}}, True),
    Condition("low light", lambda c: {"sim": {"light": 0.03}}),
    Condition("moving shadows", lambda c: {"sim": {"moving_shadows": 0.7}}),
    Condition("blur", lambda c: {"sim": {"min_exposure_s": 0.02}}),
    Condition("unseen textures", lambda c: {"sim": {"randomize": True, "unseen_textures": True}}),
    Condition("pitch -3 deg", lambda c: {"sim": {"camera_pitch_deg": c.sim.camera_pitch_deg - 3}}),
    Condition("pitch +3 deg", lambda c: {"sim": {"camera_pitch_deg": c.sim.camera_pitch_deg + 3}}),
    Condition("height -1 cm", lambda c: {"sim": {"camera_height_m": c.sim.camera_height_m - 0.01}}),
    Condition("height +1 cm", lambda c: {"sim": {"camera_height_m": c.sim.camera_height_m + 0.01}}),
    Condition("throttle 0.3", lambda c: {"autopilot": {"throttle": 0.3}}, True),
    Condition("throttle 0.5", lambda c: {"autopilot": {"throttle": 0.5}}, True),
]


def condition_config(cfg: Config, condition: Condition) -> Config:
    changes = condition.changes(cfg)
    return cfg.replace(**changes) if changes else cfg


def _cell(args: tuple) -> dict:
    """One drive, in a worker process."""
    cfg, condition_name, track, seconds, seed, model = args
    import cv2

    from rolle.sim.scoring import evaluate

    cv2.setNumThreads(1)  # one core per cell: the cells are the parallelism
    t0 = time.perf_counter()
    result = evaluate(cfg, track, seconds, seed, model).to_dict()
    result["condition"] = condition_name
    result["wall_s"] = round(time.perf_counter() - t0, 2)
    return result


def suite_tracks(track: str | None, folder: str | None) -> list[str]:
    """What the suite drives: one track, the track files in a folder, or the shipped ones."""
    if track is not None:
        return [track]
    if folder is None:
        return shipped_tracks()
    files = sorted(str(p) for p in Path(folder).expanduser().glob("*.json"))
    if not Path(folder).expanduser().is_dir():
        raise UserError(f"--tracks {folder}: no such folder")
    if not files:
        raise UserError(f"--tracks {folder}: no track files (*.json) in it")
    return files


def run_suite(
    cfg: Config,
    tracks: list[str],
    seconds: float,
    seed: int = DEFAULT_SEED,
    model: str | None = None,
    jobs: int | None = None,
    progress: Callable[[dict], None] | None = None,
) -> dict:
    """Every track x condition; returns the suite's JSON (cells, worst cell, pass)."""
    for t in tracks:
        load_track(t)  # a bad track is a one-line error before any process starts
    if model is not None and not Path(model).is_file():
        raise UserError(f"model file {model} does not exist")
    cells, refs = [], {}
    for t in tracks:
        for cond in CONDITIONS:
            c = condition_config(cfg, cond)
            cells.append((c, cond.name, t, seconds, seed, model))
            if model is not None:
                key = (t, cond.name if cond.moves_the_expert else "nominal")
                if key not in refs:
                    refs[key] = (c, key[1], t, seconds, seed, None)
    tasks = cells + list(refs.values())
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    jobs = max(1, min(jobs or cores or 1, len(tasks)))
    t0 = time.perf_counter()
    results: dict[int, dict] = {}
    if jobs == 1:
        for k, task in enumerate(tasks):
            results[k] = _cell(task)
            if progress and k < len(cells):
                progress(results[k])
    else:
        # Not fork: a parent that already ran onnxruntime (its thread pools) would hang the
        # children. A fork server starts clean and forks each worker from there.
        if "forkserver" in multiprocessing.get_all_start_methods():
            context = multiprocessing.get_context("forkserver")
            context.set_forkserver_preload(["rolle.sim.scoring"])
        else:
            context = multiprocessing.get_context("spawn")
        with concurrent.futures.ProcessPoolExecutor(jobs, mp_context=context) as pool:
            futures = {pool.submit(_cell, task): k for k, task in enumerate(tasks)}
            for future in concurrent.futures.as_completed(futures):
                k = futures[future]
                results[k] = future.result()
                if progress and k < len(cells):
                    progress(results[k])
    expert = {}
    for k, key in enumerate(refs, start=len(cells)):
        expert[key] = results[k]
    rows = []
    by_name = {c.name: c for c in CONDITIONS}
    for k, (_, name, t, *_rest) in enumerate(cells):
        r = results[k]
        row = {
            "track": r["track"],
            "condition": name,
            "autonomy": r["autonomy"],
            "interventions": r["interventions"],
            "mean_abs_cte_m": r["mean_abs_cte_m"],
            "best_lap_s": r["best_lap_s"],
            "laps": r["laps"],
            "max_lateral_accel_m_s2": r["max_lateral_accel_m_s2"],
            "mean_speed_m_s": r.get("mean_speed_m_s"),
            "max_speed_m_s": r.get("max_speed_m_s"),
        }
        if model is not None:
            ref = expert[(t, name if by_name[name].moves_the_expert else "nominal")]
            row["expert_best_lap_s"] = ref["best_lap_s"]
            row["lap_ratio"] = lap_ratio(r["best_lap_s"], ref["best_lap_s"])
        rows.append(row)
    worst = min(rows, key=lambda r: (r["autonomy"], -r["interventions"], -r["mean_abs_cte_m"]))
    driver = Path(model).name if model else "expert"
    return {
        "suite": "rolle",
        "driver": driver,
        "seconds": seconds,
        "seed": seed,
        "throttle": cfg.autopilot.throttle,
        "tracks": sorted({r["track"] for r in rows}, key=[r["track"] for r in rows].index),
        "conditions": [c.name for c in CONDITIONS],
        "cells": rows,
        "worst": worst,
        "passed": all(r["autonomy"] >= PASS_AUTONOMY for r in rows),
        "jobs": jobs,
        "wall_s": round(time.perf_counter() - t0, 1),
    }


def lap_ratio(best_lap_s: float | None, expert_best_lap_s: float | None) -> float | None:
    """The model's best lap over the expert's under the same settings (1.10: 10% slower);
    None when either drove no whole lap."""
    if not best_lap_s or not expert_best_lap_s:
        return None
    return round(best_lap_s / expert_best_lap_s, 3)


def table(suite: dict) -> str:
    """The suite as a text table, one row per cell, and the worst cell."""
    expert = any("expert_best_lap_s" in r for r in suite["cells"])
    head = ["track", "condition", "autonomy %", "interventions", "mean |cte| m", "best lap s"]
    if expert:
        head += ["expert lap s", "lap ratio"]
    lines = [head]
    for r in suite["cells"]:
        lap = "-" if r["best_lap_s"] is None else f"{r['best_lap_s']:.2f}"
        row = [
            r["track"],
            r["condition"],
            f"{r['autonomy']:.1f}",
            str(r["interventions"]),
            f"{r['mean_abs_cte_m']:.3f}",
            lap,
        ]
        if expert:
            ref, ratio = r.get("expert_best_lap_s"), r.get("lap_ratio")
            row.append("-" if ref is None else f"{ref:.2f}")
            row.append("-" if ratio is None else f"{ratio:.3f}")
        lines.append(row)
    widths = [max(len(line[i]) for line in lines) for i in range(len(head))]
    text = [
        "  ".join(
            v.ljust(w) if i < 2 else v.rjust(w)
            for i, (v, w) in enumerate(zip(line, widths, strict=True))
        )
        for line in lines
    ]
    w = suite["worst"]
    text.append("")
    text.append(
        f"worst cell: {w['track']} / {w['condition']}: autonomy {w['autonomy']:.1f}%, "
        f"{w['interventions']} interventions, mean |cte| {w['mean_abs_cte_m']:.3f} m"
    )
    text.append(
        f"{suite['driver']}, {suite['seconds']:g} s per cell, seed {suite['seed']}, "
        f"throttle {suite['throttle']:g}: "
        + ("every cell at 98% or more" if suite["passed"] else "some cells below 98%")
        + f" ({suite['wall_s']:g} s on {suite['jobs']} processes)"
    )
    return "\n".join(text)


def run_suite_command(cfg: Config, args, seconds: float, seed: int) -> int:
    track = args.track if args.track is not None else None
    tracks = suite_tracks(track, args.tracks)
    model = None if args.expert else args.model

    def progress(r: dict) -> None:
        print(
            f"  {r['track']} / {r['condition']}: {r['autonomy']:.1f}% ({r['wall_s']:g} s)",
            file=sys.stderr,
            flush=True,
        )

    suite = run_suite(cfg, tracks, seconds, seed, model, args.jobs, progress)
    print(table(suite), flush=True)
    text = json.dumps(suite)
    if args.json:
        Path(args.json).write_text(json.dumps(suite, indent=2) + "\n", encoding="utf-8")
    print(text, flush=True)
    return 0
