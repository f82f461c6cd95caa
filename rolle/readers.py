"""Work for the readers of recorded runs, done where it cannot slow the car.

Parsing a run's log (for `GET /api/runs/{id}/log`, its frames and its exclusions) and
a run's details (`GET /api/runs/{id}`) takes a core for a good fraction of a second on a
long run, and clients may ask again and again. In the daemon's process that work would
hold the interpreter's lock against the drive loop. So it runs here instead:

- in one child process (`python -m rolle.readers`), one request at a time, at the
  priority of background work (rolle.realtime.background_nice: nice 10 while the control
  loop is real-time, else the lowest there is, SCHED_IDLE, which runs only on a core
  nobody else wants),
  with its own memory limit (RLIMIT_AS), and within a CPU budget: between slices of
  work it sleeps as long as it takes to use at most `cpu_share` of one core over time
  (after a rest, BURST_S of CPU at once: one run opens at full speed, a stream of them
  is held back). A single request gets at most MAX_TASK_CPU_S of CPU;
- stopped (SIGSTOP) while the car drives autonomously, as scoring pauses, and continued
  once it is back in manual. A request that needs the child meanwhile is refused at once
  with `ReaderPaused` (HTTP 503 with `Retry-After`); what is cached is still answered;
- with the results kept in the daemon within `cache_bytes` (least recently used out
  first), so a log is parsed once per change of its file, and with at most MAX_QUEUED
  different requests waiting for the child (`ReaderBusy` beyond that);
- and what the server sends of them held to SEND_BYTES_PER_S in all (`sending`).

A child that dies (a crash, the OOM killer) fails what it was doing with ReaderFailed
and the next request starts a fresh one. An idle child is ended after IDLE_EXIT_S.
Nothing here knows about HTTP.
"""

from __future__ import annotations

import asyncio
import contextlib
import io
import json
import logging
import os
import pickle
import signal
import sys
import time
from collections import OrderedDict
from collections.abc import Awaitable, Callable, Hashable
from dataclasses import dataclass
from pathlib import Path

from rolle import parentdeath, realtime
from rolle.errors import UserError

log = logging.getLogger("rolle.readers")

MAX_QUEUED = 8  # different requests waiting for the child; one client asks for one at a time
MAX_TASK_CPU_S = 60.0  # one request's CPU in the child (a 60,000-frame log takes under 1 s)
BURST_S = 1.0  # CPU the child may use at once after a rest, before its share holds it back
IDLE_EXIT_S = 120.0  # an idle child gives its memory back
PAUSE_POLL_S = 0.1  # how often the car's mode is looked at while there is a child
RETRY_AFTER_S = 5  # what a refused client is told to wait
# Log bodies go out at this rate in all, however many read them: on loopback, six
# clients reading cached logs as fast as they come took 250 MB/s and a quarter of a
# core from the daemon (at 8 MB/s, 0.06 of a core). A phone on the car's Wi-Fi gets a
# few MB/s anyway, and after a rest the burst sends one long run's log (a 60,000-frame
# run: 0.6 MB) at once.
SEND_BYTES_PER_S = 4 << 20
SEND_BURST = 1 << 20
_HEAD = 8  # a message's length, big-endian, before its pickle


class ReaderPaused(Exception):
    """The car drives autonomously: nothing new is read until it is back in manual."""


class ReaderBusy(Exception):
    """Too many different reads wait already."""


class ReaderFailed(UserError):
    """The reader's child process stopped (or refused the work); one line for the user."""


@dataclass(frozen=True)
class ReaderLimits:
    cache_bytes: int = 32 << 20
    memory_mb: int = 256
    cpu_share: float = 0.5  # of one core
    burst_s: float = BURST_S


class ByteCache:
    """Values by name, each valid for one key (its file's size and mtime), least recently
    used out first, within `max_bytes`. A value bigger than the whole budget is not kept."""

    def __init__(self, max_bytes: int) -> None:
        self.max_bytes = max_bytes
        self.nbytes = 0
        self._items: OrderedDict[Hashable, tuple[Hashable, object, int]] = OrderedDict()

    def get(self, name: Hashable, key: Hashable):
        item = self._items.get(name)
        if item is None or item[0] != key:
            return None
        self._items.move_to_end(name)
        return item[1]

    def put(self, name: Hashable, key: Hashable, value, nbytes: int) -> None:
        old = self._items.pop(name, None)
        if old is not None:
            self.nbytes -= old[2]
        if nbytes > self.max_bytes:
            return
        self._items[name] = (key, value, nbytes)
        self.nbytes += nbytes
        while self.nbytes > self.max_bytes:
            _, (_, _, dropped) = self._items.popitem(last=False)
            self.nbytes -= dropped

    def __len__(self) -> int:
        return len(self._items)


class SendRate:
    """Bytes a second shared by every sender: a token bucket for one event loop.

    `take(n)` returns once `n` bytes may go (at once while the bucket holds them)."""

    def __init__(
        self,
        rate: float,
        burst: float,
        clock: Callable[[], float] = time.monotonic,
        sleep: Callable[[float], Awaitable] = asyncio.sleep,
    ) -> None:
        self.rate, self.burst, self.clock, self.sleep = rate, burst, clock, sleep
        self.tokens = burst
        self.mark = clock()

    async def take(self, n: int) -> None:
        while True:
            now = self.clock()
            self.tokens = min(self.burst, self.tokens + (now - self.mark) * self.rate)
            self.mark = now
            need = min(n, self.burst)  # a piece bigger than the burst: when full
            if self.tokens >= need - 1e-6:  # rounding never leaves a wait shorter than a tick
                self.tokens -= n
                return
            await self.sleep((need - self.tokens) / self.rate)


def _details_key(run_dir: Path, active: bool) -> tuple:
    from rolle.pipeline.review import log_key

    try:
        st = os.stat(run_dir / "run.json")
        meta = (st.st_size, st.st_mtime_ns)
    except FileNotFoundError:
        meta = None
    return log_key(run_dir), meta, active


class RunReader:
    """The daemon's side: the child, its queue, its pause and the cache. Use from one
    event loop; `may_run()` says whether the child may work now."""

    def __init__(self, limits: ReaderLimits, may_run: Callable[[], bool] = lambda: True) -> None:
        self.limits = limits
        self.may_run = may_run
        self.cache = ByteCache(limits.cache_bytes)
        self.sending = SendRate(SEND_BYTES_PER_S, SEND_BURST)  # for the server's log bodies
        self._proc: asyncio.subprocess.Process | None = None
        self._starting: asyncio.Future | None = None
        self._pending: dict[int, asyncio.Future] = {}  # by request id, in the child
        self._waiting: dict[Hashable, asyncio.Future] = {}  # by what is asked, for sharing
        self._next_id = 0
        self._paused = False
        self._retire: asyncio.TimerHandle | None = None
        self._tasks: set[asyncio.Task] = set()
        self.closed = False

    @property
    def pid(self) -> int | None:
        return self._proc.pid if self._proc is not None else None

    @property
    def paused(self) -> bool:
        """Whether the child is stopped now (the car drives autonomously)."""
        return self._paused

    # -- what the server asks --

    async def log(self, run_dir: Path):
        """The run's parsed log (rolle.pipeline.review.RunLog), from the cache or the child.

        FileNotFoundError when the run has gone; ReaderPaused, ReaderBusy, ReaderFailed."""
        from rolle.pipeline.review import log_key

        key = await asyncio.to_thread(log_key, run_dir)
        name = ("log", run_dir)
        hit = self.cache.get(name, key)
        if hit is not None:
            return hit

        def keep(parsed) -> None:
            self.cache.put(name, parsed.key, parsed, parsed.nbytes)

        return await self._ask((name, key), ("log", str(run_dir)), keep)

    async def details(self, data_dir: Path, run_id: str, run_dir: Path, active: bool) -> bytes:
        """The run's details (GET /api/runs/{id}) as JSON, from the cache or the child."""
        key = await asyncio.to_thread(_details_key, run_dir, active)
        name = ("details", run_dir)
        hit = self.cache.get(name, key)
        if hit is not None:
            return hit

        def keep(body: bytes) -> None:
            self.cache.put(name, key, body, len(body) + 256)

        return await self._ask((name, key), ("details", str(data_dir), run_id, bool(active)), keep)

    async def _ask(self, what: Hashable, request: tuple, keep: Callable) -> object:
        if self.closed:
            raise ReaderFailed("the daemon is stopping")
        fut = self._waiting.get(what)
        if fut is None:
            if not self.may_run():
                raise ReaderPaused
            if len(self._waiting) >= MAX_QUEUED:
                raise ReaderBusy
            # Registered before the first await: whoever asks the same meanwhile shares it.
            fut = self._waiting[what] = asyncio.get_running_loop().create_future()

            def done(f: asyncio.Future) -> None:
                self._waiting.pop(what, None)
                if not f.cancelled() and f.exception() is None:
                    keep(f.result())  # kept even if every asker has left meanwhile

            fut.add_done_callback(done)
            try:
                await self._submit(request, fut)
            except ReaderFailed as exc:
                if not fut.done():
                    fut.set_exception(exc)
            except asyncio.CancelledError:  # the asker left before the child had it
                if not fut.done() and fut not in self._pending.values():
                    fut.set_exception(ReaderFailed("the read was abandoned; try again"))
                raise
        while True:
            # Never cancels the work: the next asker, or the cache, gets its result.
            finished, _ = await asyncio.wait({fut}, timeout=PAUSE_POLL_S)
            if finished:
                return fut.result()
            if not self.may_run():
                raise ReaderPaused

    # -- the child --

    async def _submit(self, request: tuple, fut: asyncio.Future) -> None:
        """Send `request` to the child; its reply will settle `fut`."""
        proc = await self._child()
        self._next_id += 1
        rid = self._next_id
        self._pending[rid] = fut
        if self._retire is not None:
            self._retire.cancel()
            self._retire = None
        data = pickle.dumps((rid, request), protocol=pickle.HIGHEST_PROTOCOL)
        try:
            proc.stdin.write(len(data).to_bytes(_HEAD, "big") + data)
            await proc.stdin.drain()
        except (ConnectionError, RuntimeError) as exc:
            self._pending.pop(rid, None)
            raise ReaderFailed(f"the run reader stopped: {exc}") from None

    async def _child(self) -> asyncio.subprocess.Process:
        if self._proc is not None and self._proc.returncode is None:
            return self._proc
        if self._starting is None:  # one start, however many ask at once
            self._starting = asyncio.ensure_future(self._start())
        try:
            return await asyncio.shield(self._starting)
        finally:
            if self._starting is not None and self._starting.done():
                self._starting = None

    async def _start(self) -> asyncio.subprocess.Process:
        argv, env = child_command(self.limits)
        try:
            proc = await asyncio.create_subprocess_exec(
                *argv,
                env=env,
                stdin=asyncio.subprocess.PIPE,
                stdout=asyncio.subprocess.PIPE,
            )
        except OSError as exc:
            raise ReaderFailed(f"cannot start the run reader: {exc.strerror or exc}") from None
        self._proc = proc
        for work in (self._replies(proc), self._watch(proc)):
            task = asyncio.ensure_future(work)
            self._tasks.add(task)
            task.add_done_callback(self._tasks.discard)
        return proc

    async def _replies(self, proc: asyncio.subprocess.Process) -> None:
        """Each reply to the future of its request; when the child ends, every pending
        request fails with ReaderFailed."""
        try:
            while True:
                head = await proc.stdout.readexactly(_HEAD)
                data = await proc.stdout.readexactly(int.from_bytes(head, "big"))
                rid, ok, value = _ReplyUnpickler(io.BytesIO(data)).load()
                fut = self._pending.pop(rid, None)
                if fut is not None and not fut.done():
                    if ok:
                        fut.set_result(value)
                    else:
                        kind, text = value
                        fut.set_exception(
                            FileNotFoundError(text) if kind == "gone" else ReaderFailed(text)
                        )
                if not self._pending and not self.closed:
                    self._idle_later(proc)
        except (asyncio.IncompleteReadError, ConnectionError):
            pass
        except Exception:  # a reply that is not one: the child is not to be trusted
            log.exception("the run reader sent a bad reply; ending it")
            _signal(proc, signal.SIGKILL)
        code = await proc.wait()
        if self._proc is proc:
            self._proc = None
        failed = [f for f in self._pending.values() if not f.done()]
        self._pending.clear()
        if failed and not self.closed:
            log.error("the run reader stopped (exit %s) with %d requests", code, len(failed))
        for f in failed:
            f.set_exception(ReaderFailed(f"the run reader stopped (exit {code}); try again"))

    def _idle_later(self, proc) -> None:
        if self._retire is not None:
            self._retire.cancel()
        self._retire = asyncio.get_running_loop().call_later(IDLE_EXIT_S, self._end_idle, proc)

    def _end_idle(self, proc) -> None:
        self._retire = None
        if self._proc is proc and not self._pending:
            self._proc = None
            proc.stdin.close()  # its end of file: the child exits

    async def _watch(self, proc: asyncio.subprocess.Process) -> None:
        """Stops the child while the car drives autonomously, continues it after (and once
        it is retired, so that it can read its end of file and exit)."""
        stopped = False
        while proc.returncode is None:
            stop = self._proc is proc and not self.closed and not self.may_run()
            if stop != stopped:
                _signal(proc, signal.SIGSTOP if stop else signal.SIGCONT)
                stopped = self._paused = stop
                log.info(
                    "run reader %s", "paused: the car drives autonomously" if stop else "resumed"
                )
            await asyncio.sleep(PAUSE_POLL_S)
        if self._proc is None or self._proc is proc:
            self._paused = False

    async def close(self) -> None:
        """End the child (at once; what it was doing no longer matters)."""
        self.closed = True
        if self._retire is not None:
            self._retire.cancel()
        proc, self._proc = self._proc, None
        if proc is not None and proc.returncode is None:
            _signal(proc, signal.SIGKILL)
        for task in list(self._tasks):
            with contextlib.suppress(asyncio.TimeoutError, asyncio.CancelledError):
                async with asyncio.timeout(2.0):
                    await task
        for task in list(self._tasks):
            task.cancel()


def _signal(proc, sig) -> None:
    with contextlib.suppress(ProcessLookupError):
        proc.send_signal(sig)


class _ReplyUnpickler(pickle.Unpickler):
    """Only what a reply holds: a child that went wrong cannot run code in the daemon."""

    ALLOWED = {
        ("rolle.pipeline.review", "RunLog"),
        ("array", "array"),
        ("array", "_array_reconstructor"),
    }

    def find_class(self, module: str, name: str):
        if (module, name) not in self.ALLOWED:
            raise pickle.UnpicklingError(f"a reply may not hold {module}.{name}")
        return super().find_class(module, name)


def child_command(limits: ReaderLimits) -> tuple[list[str], dict[str, str]]:
    argv = [sys.executable, "-m", "rolle.readers", str(int(limits.memory_mb))]
    argv += [repr(float(limits.cpu_share)), repr(float(limits.burst_s))]
    env = {k: v for k, v in os.environ.items() if not k.startswith(("NOTIFY_", "WATCHDOG_"))}
    env = parentdeath.child_env(env, background=True)  # its priority decided now, by the daemon
    package_root = str(Path(__file__).resolve().parents[1])  # rolle importable from a checkout
    env["PYTHONPATH"] = os.pathsep.join(filter(None, [package_root, env.get("PYTHONPATH")]))
    env["MALLOC_ARENA_MAX"] = "2"
    env["OMP_NUM_THREADS"] = env["OPENBLAS_NUM_THREADS"] = "1"
    return argv, env


# -- the child process --


class CpuShare:
    """A gate between slices of work, as a token bucket: the process may use `share` of
    one core over time, and up to `burst_s` of CPU at once after a rest (so that opening
    one run is not slowed, and reading one after another is). It sleeps when it is over;
    TimeoutError once one request has used MAX_TASK_CPU_S."""

    def __init__(
        self,
        share: float,
        burst_s: float = BURST_S,
        clock: Callable[[], float] = time.process_time,
        wall: Callable[[], float] = time.monotonic,
        sleep: Callable[[float], None] = time.sleep,
    ) -> None:
        self.share, self.burst_s = share, burst_s
        self.clock, self.wall, self.sleep = clock, wall, sleep
        self.tokens = burst_s
        self.cpu_mark = self.started = clock()
        self.wall_mark = wall()

    def start(self) -> None:
        self.started = self.clock()

    def __call__(self) -> None:
        cpu, now = self.clock(), self.wall()
        if cpu - self.started > MAX_TASK_CPU_S:
            raise TimeoutError(f"reading took over {MAX_TASK_CPU_S:g} s of CPU")
        refill = (now - self.wall_mark) * self.share
        self.tokens = min(self.burst_s, self.tokens + refill) - (cpu - self.cpu_mark)
        self.cpu_mark, self.wall_mark = cpu, now
        if self.tokens < 0 and self.share < 1.0:
            self.sleep(-self.tokens / self.share)  # until the bucket is back at empty
            self.tokens = 0.0
            self.cpu_mark, self.wall_mark = self.clock(), self.wall()


def _background_priority() -> None:
    """The daemon's background priority (SCHED_IDLE where it sent none); killed with the
    daemon (a stopped child must not outlive a killed one), and first when memory runs out."""
    with contextlib.suppress(OSError):
        with open("/proc/self/oom_score_adj", "w") as f:
            f.write("1000")
    defaults = {parentdeath.ENV: str(os.getppid()), parentdeath.NICE_ENV: str(realtime.LOWEST_NICE)}
    parentdeath.from_env({**defaults, **os.environ})


def _limit_memory(memory_mb: int) -> None:
    """`memory_mb` of address space on top of what the process holds after its imports."""
    import resource

    try:
        with open("/proc/self/status", encoding="ascii") as f:
            size_kb = next(int(x.split()[1]) for x in f if x.startswith("VmSize:"))
    except (OSError, StopIteration, ValueError, IndexError):
        return  # not Linux: SCHED_IDLE and the CPU share still hold
    limit = (size_kb << 10) + (memory_mb << 20)
    _soft, hard = resource.getrlimit(resource.RLIMIT_AS)
    if hard != resource.RLIM_INFINITY:
        limit = min(limit, hard)
    resource.setrlimit(resource.RLIMIT_AS, (limit, limit))


def _do(request: tuple, gate: CpuShare, memory_mb: int):
    from rolle.pipeline import review, runstore

    kind, *args = request
    too_big = f"the run is too large to read within {memory_mb} MB (server.log_reader_memory_mb)"
    if kind == "log":
        run_dir = Path(args[0])
        try:
            return review.build_log(run_dir, gate)
        except MemoryError:
            return review.unreadable_log(review.log_key(run_dir), too_big)
        except TimeoutError as exc:
            return review.unreadable_log(review.log_key(run_dir), str(exc))
    if kind == "details":
        data_dir, run_id, active = Path(args[0]), args[1], args[2]
        try:
            info = runstore.details(data_dir, run_id, active, gate=gate)
        except (MemoryError, TimeoutError) as exc:
            p = runstore.run_path(data_dir, run_id)
            why = too_big if isinstance(exc, MemoryError) else str(exc)
            info = runstore.unreadable_details(p, runstore.summary(p, active), why)
        return json.dumps(info).encode()
    raise ValueError(f"unknown request {kind!r}")


def _read_exactly(f, n: int) -> bytes | None:
    data = b""
    while len(data) < n:
        more = f.read(n - len(data))
        if not more:
            return None
        data += more
    return data


def child_main(memory_mb: int, cpu_share: float, burst_s: float) -> int:
    _background_priority()
    parent = os.getppid()
    # The protocol has fd 1 to itself; anything printed goes to stderr (the daemon's log).
    out = os.fdopen(os.dup(1), "wb")
    os.dup2(2, 1)
    inp = sys.stdin.buffer
    from rolle.pipeline import review, runstore  # noqa: F401  (imported before the limit)

    _limit_memory(memory_mb)
    gate = CpuShare(cpu_share, burst_s)
    while os.getppid() == parent:
        head = _read_exactly(inp, _HEAD)
        if head is None:
            return 0
        data = _read_exactly(inp, int.from_bytes(head, "big"))
        if data is None:
            return 0
        rid, request = pickle.loads(data)
        gate.start()
        try:
            reply = (rid, True, _do(request, gate, memory_mb))
        except (FileNotFoundError, runstore.RunNotFound):  # deleted while it waited
            reply = (rid, False, ("gone", "no such run"))
        except UserError as exc:
            reply = (rid, False, ("failed", str(exc)))
        except Exception as exc:  # a bug: one line to the daemon, the traceback to the log
            log.exception("run reader: %s failed", request[0])
            reply = (rid, False, ("failed", f"internal error: {type(exc).__name__}: {exc}"))
        data = pickle.dumps(reply, protocol=pickle.HIGHEST_PROTOCOL)
        out.write(len(data).to_bytes(_HEAD, "big") + data)
        out.flush()
        gate()  # the share, for the work since the last slice
    return 0


if __name__ == "__main__":
    logging.basicConfig(level=logging.WARNING, format="rolle.readers: %(message)s")
    sys.exit(child_main(int(sys.argv[1]), float(sys.argv[2]), float(sys.argv[3])))
