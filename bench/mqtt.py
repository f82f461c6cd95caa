"""MQTT control latency beside the websocket's, in one run: a script, not a test.

The time from publishing `<prefix>steering` to the PCA9685 register write on the fake
bus (publisher -> Mosquitto on loopback -> the daemon's bridge -> the car API -> the
chip), p50/p99 over N messages, while 4 viewers in another process receive frames at
the camera's 32 fps and the bridge publishes telemetry at 10 Hz. Then the websocket
`drive` figure with bench/control_latency.py's method, in the same run, against the
same daemon, and the broker hop alone (publish -> a plain subscriber), which is the
part of the MQTT figure that is not RollE's. Rounds alternate the three, so a noisy
neighbour hurts each alike; the summary is the median of the rounds. Needs the
`mosquitto` broker (started here, on a free loopback port).

    nice -n 19 python bench/mqtt.py [--messages 2000] [--rounds 3] [--camera sim|pattern]
"""

from __future__ import annotations

import argparse
import asyncio
import json
import shutil
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import aiomqtt

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

from control_latency import measure_latency, percentile, start_daemon_thread  # noqa: E402
from serve import TOKEN  # noqa: E402

from rolle.config import Config  # noqa: E402
from rolle.hw.pca9685 import channel_register  # noqa: E402

PREFIX = "RollE/bench/"
NODELAY = ((socket.IPPROTO_TCP, socket.TCP_NODELAY, 1),)  # as aiohttp's websocket client does


def start_broker(folder: Path) -> tuple[subprocess.Popen, int]:
    binary = shutil.which("mosquitto") or "/usr/sbin/mosquitto"
    if not Path(binary).exists():
        raise SystemExit("bench/mqtt.py needs the mosquitto broker (apt install mosquitto)")
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    conf = folder / "mosquitto.conf"
    # set_tcp_nodelay: without it the broker's small packets wait for the car's delayed
    # ACK (Nagle), and about 1 in 100 commands arrives 40 ms late.
    conf.write_text(
        f"listener {port} 127.0.0.1\nallow_anonymous true\npersistence false\n"
        "set_tcp_nodelay true\n"
    )
    proc = subprocess.Popen([binary, "-c", str(conf)], stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 10
    while time.monotonic() < deadline:
        try:
            socket.create_connection(("127.0.0.1", port), 0.2).close()
            return proc, port
        except OSError:
            time.sleep(0.02)
    raise SystemExit("mosquitto did not start")


async def measure_mqtt(daemon, port: int, messages: int) -> list[float]:
    bus = daemon.hw.bus
    reg = channel_register(daemon.cfg.steering.channel)
    loop = asyncio.get_running_loop()
    waiter: dict = {}

    def on_write(w):  # on the daemon's thread
        if w.register == reg and "fut" in waiter:
            fut, expect = waiter["fut"], waiter["ticks"]
            if w.data[2] | w.data[3] << 8 == expect:
                t = w.t
                loop.call_soon_threadsafe(lambda: fut.done() or fut.set_result(t))

    bus.on_write(on_write)
    lat = []
    async with aiomqtt.Client("127.0.0.1", port, socket_options=NODELAY) as client:
        for i in range(messages):
            steering = -0.9 + (i % 10) * 0.2  # consecutive values differ by more than one PWM step
            ticks = daemon.hw.pwm.ticks_for(daemon.hw.steering.pulse_for(steering))
            fut = loop.create_future()
            waiter.update(fut=fut, ticks=ticks)
            sent = time.perf_counter()
            await client.publish(PREFIX + "steering", f"{steering:.3f}")
            written = await asyncio.wait_for(fut, 2.0)
            lat.append((written - sent) * 1000.0)
            waiter.clear()
            await asyncio.sleep(0.008)  # ~100 a second: under the bridge's drive rate limit
    return lat


async def measure_hop(port: int, messages: int) -> list[float]:
    """The broker alone: publish -> a plain subscriber in this process, no car involved."""
    lat = []
    async with (
        aiomqtt.Client("127.0.0.1", port, socket_options=NODELAY) as sub,
        aiomqtt.Client("127.0.0.1", port, socket_options=NODELAY) as pub,
    ):
        await sub.subscribe(PREFIX + "hop")
        incoming = sub.messages.__aiter__()
        for i in range(messages):
            sent = time.perf_counter()
            await pub.publish(PREFIX + "hop", str(i))
            await asyncio.wait_for(incoming.__anext__(), 2.0)
            lat.append((time.perf_counter() - sent) * 1000.0)
            await asyncio.sleep(0.008)
    return lat


def wait_released(daemon, seconds: float = 5.0) -> None:
    """One pilot at a time: the last one's lease runs out (the 0.5 s watchdog) first."""
    deadline = time.monotonic() + seconds
    while daemon.car.holder is not None and time.monotonic() < deadline:
        time.sleep(0.05)


def summary(name: str, rounds: list[list[float]]) -> str:
    p50 = statistics.median(statistics.median(r) for r in rounds)
    p99 = statistics.median(percentile(r, 99) for r in rounds)
    worst = max(max(r) for r in rounds)
    each = ", ".join(f"{statistics.median(r):.3f}/{percentile(r, 99):.3f}" for r in rounds)
    return f"  {name:9s} p50 {p50:.3f} ms   p99 {p99:.3f} ms   max {worst:.3f} ms   (rounds p50/p99: {each})"


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--messages", type=int, default=2000, help="per round and link (default 2000)")
    ap.add_argument("--rounds", type=int, default=3, help="MQTT and websocket rounds (default 3)")
    ap.add_argument("--viewers", type=int, default=4, help="websocket viewers (default 4)")
    ap.add_argument("--camera", default="sim", choices=("sim", "pattern"), help="(default sim)")
    args = ap.parse_args()

    with tempfile.TemporaryDirectory() as tmp:
        broker, port = start_broker(Path(tmp))
        try:
            cfg = Config().replace(
                server={"host": "127.0.0.1", "port": 0, "token": TOKEN},
                record={"data_dir": tmp},
                camera={"source": args.camera, "fps": 32.0},
                mqtt={"broker": f"mqtt://127.0.0.1:{port}", "prefix": PREFIX},
            )
            daemon, loop, thread = start_daemon_thread(cfg)
            deadline = time.monotonic() + 10
            while (daemon.car.links.get("mqtt") or {}).get("state") != "connected":
                if time.monotonic() > deadline:
                    raise SystemExit("the bridge did not connect")
                time.sleep(0.05)
            url = f"http://127.0.0.1:{daemon.port}"
            est = args.rounds * 2.5 * (args.messages * 0.006 + 1.5) + 6
            view = subprocess.Popen(
                [sys.executable, str(ROOT / "bench" / "control_latency.py"), "--viewer-process", url,
                 "--viewers", str(args.viewers), "--viewer-seconds", str(est)],
                stdout=subprocess.PIPE, text=True,
            )  # fmt: skip
            time.sleep(2.0)
            mqtt_rounds, ws_rounds, hop_rounds = [], [], []
            for _ in range(args.rounds):
                wait_released(daemon)
                mqtt_rounds.append(asyncio.run(measure_mqtt(daemon, port, args.messages)))
                wait_released(daemon)
                ws_rounds.append(asyncio.run(measure_latency(daemon, args.messages)))
                hop_rounds.append(asyncio.run(measure_hop(port, args.messages // 2)))
            out, _ = view.communicate(timeout=est + 60)
            viewer_fps = json.loads(out.strip().splitlines()[-1])["viewer_fps"]
            loop.call_soon_threadsafe(daemon.request_stop)
            thread.join(15)
        finally:
            broker.kill()
            broker.wait(5)

    print(
        f"control latency -> PCA9685 write, {args.messages} messages x {args.rounds} rounds each, "
        f"{args.viewers} viewers ({args.camera} camera), MQTT telemetry at 10 Hz:"
    )
    print(summary("MQTT", mqtt_rounds))
    print(summary("websocket", ws_rounds))
    print(summary("broker", hop_rounds) + "  <- the broker hop alone, no car")
    print(f"  viewers received {statistics.median(viewer_fps):.1f} fps each (median)")


if __name__ == "__main__":
    main()
