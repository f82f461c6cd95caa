"""Live autonomy: NVIDIA's figure for the session the car is driving now, and laps by hand.

A session runs from the moment autonomous mode starts until it ends. Each takeover
(the pilot taking the wheel without leaving the mode) is one intervention, charged
6 seconds, exactly as `rolle eval` charges the simulator's interventions:

    autonomy = 100 * (1 - interventions * 6 / autonomous_s), floored at 0
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field

SECONDS_PER_INTERVENTION = 6.0


def autonomy_percent(interventions: int, seconds: float) -> float:
    """The PilotNet paper's autonomy; 100 for a session too short to judge with no takeover."""
    if seconds <= 0:
        return 100.0 if interventions == 0 else 0.0
    return max(0.0, 100.0 * (1.0 - interventions * SECONDS_PER_INTERVENTION / seconds))


def _iso(t: float) -> str:
    from datetime import UTC, datetime

    return datetime.fromtimestamp(t, UTC).astimezone().isoformat(timespec="milliseconds")


@dataclass
class Stretch:
    """One stretch of autonomous driving, from the mode's start to its end: the autonomy
    "session" of the notices, telemetry and run.json (named apart from the car's link
    `Session`)."""

    started: float  # Unix time
    started_mono: float
    interventions: int = 0
    takeover: bool = False
    ended_mono: float | None = None
    ended: float | None = None

    def seconds(self, now_mono: float) -> float:
        end = self.ended_mono if self.ended_mono is not None else now_mono
        return max(0.0, end - self.started_mono)

    def summary(self, now_mono: float) -> dict:
        s = self.seconds(now_mono)
        return {
            "start": _iso(self.started),
            "end": _iso(self.ended) if self.ended is not None else None,
            "interventions": self.interventions,
            "autonomous_s": round(s, 2),
            "autonomy": round(autonomy_percent(self.interventions, s), 1),
        }


@dataclass
class AutonomyCounter:
    clock: Callable[[], float] = time.monotonic
    wall: Callable[[], float] = time.time
    current: Stretch | None = None
    last: Stretch | None = None

    def start(self) -> None:
        self.current = Stretch(self.wall(), self.clock())

    def end(self) -> dict | None:
        """Ends the session; returns its summary (None if none was running)."""
        s = self.current
        if s is None:
            return None
        s.takeover = False
        s.ended_mono, s.ended = self.clock(), self.wall()
        self.current, self.last = None, s
        return s.summary(s.ended_mono)

    def takeover(self, on: bool) -> bool:
        """The pilot's hands on (True) or off the wheel; True when this starts a takeover."""
        s = self.current
        if s is None or s.takeover == on:
            return False
        s.takeover = on
        if on:
            s.interventions += 1
        return on

    @property
    def taking_over(self) -> bool:
        return self.current is not None and self.current.takeover

    def fields(self) -> dict:
        """What telemetry and /api/status carry."""
        now = self.clock()
        s = self.current
        last = self.last.summary(now) if self.last is not None else None
        if s is None:
            return {
                "takeover": False,
                "interventions": 0,
                "autonomous_s": 0.0,
                "autonomy": None,
                "last_session": last,
            }
        seconds = s.seconds(now)
        return {
            "takeover": s.takeover,
            "interventions": s.interventions,
            "autonomous_s": round(seconds, 2),
            "autonomy": round(autonomy_percent(s.interventions, seconds), 1),
            "last_session": last,
        }


@dataclass
class LapTimer:
    """Laps marked by hand (a page key or the Pilot's long press) on the real car."""

    clock: Callable[[], float] = time.monotonic
    marks: list[float] = field(default_factory=list)

    def mark(self) -> float | None:
        """Marks a lap line crossing; returns the lap just completed (None for the first mark)."""
        now = self.clock()
        self.marks.append(now)
        if len(self.marks) < 2:
            return None
        return self.marks[-1] - self.marks[-2]

    def fields(self) -> dict | None:
        if not self.marks:
            return None
        laps = [b - a for a, b in zip(self.marks, self.marks[1:], strict=False)]
        return {
            "count": len(laps),
            "current_s": round(self.clock() - self.marks[-1], 2),
            "last_s": round(laps[-1], 2) if laps else None,
            "best_s": round(min(laps), 2) if laps else None,
        }
