"""Lap timing from the track's start line (the first point of its centreline), and the
wrong-way warning.

The timer follows the car's unwrapped position along the centreline (metres, growing
in the track's direction). A lap starts when the car crosses the start line moving
forward, so a car standing on the line (after a start or a Reset) starts the clock when
it drives off, not before; it ends when the car reaches the next line round, so backing
over the line and crossing it again counts once, and laps driven backwards never count.

The car is going the wrong way once it has gone WRONG_WAY_M backwards along the
centreline since it last went forwards, and the right way again once it has gone
RIGHT_WAY_M forwards: a wobble or a short reverse is not a warning, and the warning
does not flicker.
"""

from __future__ import annotations

import math

WRONG_WAY_M = 1.0  # backwards along the centreline this far: the wrong way
RIGHT_WAY_M = 0.5  # forwards again this far: the right way
_EPS = 1e-9


class LapTimer:
    def __init__(self, length: float) -> None:
        self.length = float(length)
        self.reset(0.0, 0.0)

    def reset(self, position: float, t: float) -> None:
        """Start again with the car at unwrapped position `position` (metres) at time t."""
        self._last_pos, self._last_t = position, t
        self._line: int | None = None  # the line the running lap started from
        self._start: float | None = None
        self.times: list[float] = []
        self.wrong_way = False
        self.wrong_way_s = 0.0  # time spent going the wrong way since the reset
        self._turn = position  # the furthest point in the direction the car is going

    def put_back(self, position: float) -> None:
        """The car was put back on the centreline facing along the track: the right way."""
        self.wrong_way = False
        self._turn = position

    def update(self, position: float, t: float) -> None:
        """The car is at `position` at time t (call after every physics step)."""
        last, L = self._last_pos, self.length
        if position > last:
            # The first line at or ahead of where the car was: it is crossed forwards when
            # the car is now past it.
            line = math.ceil(last / L - _EPS) if self._line is None else self._line + 1
            crossing = line * L
            if last <= crossing + _EPS and position >= crossing:
                # When, within the step, the car reached the line.
                f = (crossing - last) / (position - last)
                at = self._last_t + max(0.0, min(1.0, f)) * (t - self._last_t)
                if self._start is not None:
                    self.times.append(at - self._start)
                self._start, self._line = at, line
        self._wrong_way(position, t)
        self._last_pos, self._last_t = position, t

    def _wrong_way(self, position: float, t: float) -> None:
        if self.wrong_way:
            self.wrong_way_s += t - self._last_t
            self._turn = min(self._turn, position)
            if position >= self._turn + RIGHT_WAY_M:
                self.wrong_way, self._turn = False, position
        else:
            self._turn = max(self._turn, position)
            if position <= self._turn - WRONG_WAY_M:
                self.wrong_way, self._turn = True, position

    @property
    def count(self) -> int:
        return len(self.times)

    @property
    def best(self) -> float | None:
        return min(self.times) if self.times else None

    def state(self, t: float) -> dict:
        """{"count", "current_s", "last_s", "best_s", "wrong_way"} at time t; seconds are
        null until known."""
        return {
            "count": self.count,
            "current_s": None if self._start is None else round(t - self._start, 3),
            "last_s": round(self.times[-1], 3) if self.times else None,
            "best_s": round(self.best, 3) if self.times else None,
            "wrong_way": self.wrong_way,
        }
