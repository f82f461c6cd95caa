"""The recorded runs as the car's front-ends see them: list, details, zip, delete.

Disk work runs in a thread; a run that is being recorded cannot be deleted.
"""

from __future__ import annotations

import asyncio
import logging
from collections.abc import Callable, Iterator
from pathlib import Path

from rolle.car import codes
from rolle.car.codes import Refused
from rolle.pipeline import runstore

log = logging.getLogger("rolle.car")


class Runs:
    def __init__(self, data_dir: Path, busy: Callable[[str], bool] = lambda run_id: False) -> None:
        self.data_dir = Path(data_dir)
        self.busy = busy  # replaced by the recorder's, once the daemon has one

    def path(self, run_id: str) -> Path:
        try:
            return runstore.run_path(self.data_dir, run_id)
        except runstore.RunNotFound:
            raise Refused(codes.NOT_FOUND, "no such run") from None

    async def list(self) -> list[dict]:
        return await asyncio.to_thread(runstore.list_runs, self.data_dir, self.busy)

    def zip_chunks(self, run_id: str) -> Iterator[bytes]:
        """The run folder as zip chunks; each `next()` reads files, so call it in a thread."""
        return runstore.iter_zip(self.path(run_id))

    async def delete(self, run_id: str) -> None:
        self.path(run_id)
        if self.busy(run_id):
            raise Refused(codes.BUSY, "that run is being recorded; stop recording first")
        await asyncio.to_thread(runstore.delete, self.data_dir, run_id)
        log.info("run %s deleted", run_id)
