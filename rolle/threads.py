"""A one-thread executor whose thread never holds the process at exit.

`concurrent.futures.ThreadPoolExecutor` joins its threads when the interpreter exits, so
one inference or camera read that never returns would keep a stopped daemon alive until
systemd kills it. The car's own threads (inference, capture, the viewers' JPEGs) are
daemon threads instead: the car is at neutral before the process exits, and whatever a
stuck thread was doing no longer matters.
"""

from __future__ import annotations

import concurrent.futures
import queue
import threading

_STOP = object()


class OwnThread(concurrent.futures.Executor):
    """Runs submitted calls one after another in one daemon thread of its own."""

    def __init__(self, name: str) -> None:
        self._jobs: queue.SimpleQueue = queue.SimpleQueue()
        self._closed = False
        self._thread = threading.Thread(target=self._work, name=name, daemon=True)
        self._thread.start()

    def submit(self, fn, /, *args, **kwargs) -> concurrent.futures.Future:
        if self._closed:
            raise RuntimeError("cannot submit to a closed executor")
        future: concurrent.futures.Future = concurrent.futures.Future()
        self._jobs.put((future, fn, args, kwargs))
        return future

    def _work(self) -> None:
        while True:
            job = self._jobs.get()
            if job is _STOP:
                return
            future, fn, args, kwargs = job
            if not future.set_running_or_notify_cancel():
                continue
            try:
                result = fn(*args, **kwargs)
            except BaseException as exc:
                future.set_exception(exc)
            else:
                future.set_result(result)

    def shutdown(self, wait: bool = True, *, cancel_futures: bool = False) -> None:
        if self._closed:
            return
        self._closed = True
        if cancel_futures:
            while True:
                try:
                    job = self._jobs.get_nowait()
                except queue.Empty:
                    break
                if job is not _STOP:
                    job[0].cancel()
        self._jobs.put(_STOP)
        if wait:
            self._thread.join()

    def join(self, timeout: float) -> bool:
        """Wait at most `timeout` seconds for the thread to end (after shutdown); whether it did."""
        self._thread.join(timeout)
        return not self._thread.is_alive()

    @property
    def name(self) -> str:
        return self._thread.name

    @property
    def alive(self) -> bool:
        return self._thread.is_alive()
