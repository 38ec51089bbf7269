"""A fault-injecting TCP relay: a network cable with programmable delay, jitter and drop-outs.

Where the kernel has no ``netem`` qdisc, the multi-host tests put this relay between a device and
the router: the device connects to the relay, the relay to the router. Faults apply to both
directions and preserve TCP's byte order (a chunk is never released before the one ahead of it):

- ``delay_ms`` + ``jitter_ms``: each chunk is held ``delay_ms + U(0, jitter_ms)`` (at least as long
  as the chunk before it);
- flapping every ``flap_period_s`` for ``flap_down_s``: ``flap_mode = "cut"`` resets every
  connection and refuses new ones while down (a router or Wi-Fi reset); ``"stall"`` holds all data
  while down and releases it after (a short radio drop-out under TCP).

Control: one JSON object per line on stdin, e.g. ``{"delay_ms": 40, "jitter_ms": 20}`` or
``{"flap_period_s": 2, "flap_down_s": 0.4, "flap_mode": "cut"}``; ``{"stats": true}`` prints the
counters as one JSON line on stdout (``max_hold_ms``: the longest hold since the previous
report); ``{"ready": true, ...}`` is printed once listening.

    python -m lab.faultrelay --listen 10.77.0.254:7447 --upstream 10.77.0.2:7447
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import random
import sys
import time
from dataclasses import asdict, dataclass, field, fields, replace

from portcas.bounds import bounded, check_bounds
from portcas.errors import ConfigError


@dataclass
class Faults:
    delay_ms: float = bounded(0.0, ge=0)
    jitter_ms: float = bounded(0.0, ge=0)
    flap_period_s: float = bounded(0.0, ge=0)
    flap_down_s: float = bounded(0.0, ge=0)
    flap_mode: str = "cut"

    def __post_init__(self) -> None:
        check_bounds(self, "")
        if self.flap_mode not in ("cut", "stall"):
            raise ConfigError(f"flap_mode {self.flap_mode!r}; expected cut or stall")

    def update(self, d: dict[str, object]) -> None:
        """Set the faults named in ``d``, all or none; ``ValueError`` says which one is wrong."""
        known = {f.name for f in fields(self)}
        for key in d:
            if key not in known:
                raise ValueError(f"unknown fault {key!r}")
        numbers = {k: float(v) for k, v in d.items() if k != "flap_mode"}  # type: ignore[arg-type]
        try:
            checked = replace(self, **{**d, **numbers})
        except ConfigError as exc:
            raise ValueError(str(exc)) from None
        self.__dict__.update(vars(checked))


@dataclass
class Counters:
    connections: int = 0
    refused: int = 0
    cut: int = 0
    down_events: int = 0
    bytes_up: int = 0
    bytes_down: int = 0
    chunks: int = 0
    max_hold_ms: float = 0.0
    down: bool = False
    faults: dict[str, object] = field(default_factory=dict)


class Relay:
    def __init__(self, upstream: tuple[str, int], seed: int = 0) -> None:
        self.upstream = upstream
        self.faults = Faults()
        self.counters = Counters()
        self.rng = random.Random(seed)
        self.up_event = asyncio.Event()
        self.up_event.set()
        self.links: set[asyncio.Task[None]] = set()

    # -- one direction of one connection
    async def _pump(
        self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter, up: bool
    ) -> None:
        queue: asyncio.Queue[tuple[float, float, bytes]] = asyncio.Queue()
        last_release = 0.0

        async def release() -> None:
            while True:
                t_release, t_in, chunk = await queue.get()
                if not chunk:
                    return
                wait = t_release - time.monotonic()
                if wait > 0:
                    await asyncio.sleep(wait)
                await self.up_event.wait()  # stall mode holds data while the link is down
                hold_ms = (time.monotonic() - t_in) * 1e3
                self.counters.max_hold_ms = max(self.counters.max_hold_ms, hold_ms)
                writer.write(chunk)
                await writer.drain()

        sender = asyncio.create_task(release())
        try:
            while True:
                chunk = await reader.read(65536)
                if not chunk:
                    break
                hold_s = (self.faults.delay_ms + self.rng.uniform(0.0, self.faults.jitter_ms)) / 1e3
                last_release = max(last_release, time.monotonic() + hold_s)
                self.counters.chunks += 1
                if up:
                    self.counters.bytes_up += len(chunk)
                else:
                    self.counters.bytes_down += len(chunk)
                await queue.put((last_release, time.monotonic(), chunk))
            await queue.put((0.0, 0.0, b""))
            await sender
        finally:
            sender.cancel()
            with contextlib.suppress(Exception):
                writer.close()

    async def handle(self, c_reader: asyncio.StreamReader, c_writer: asyncio.StreamWriter) -> None:
        if not self.up_event.is_set() and self.faults.flap_mode == "cut":
            self.counters.refused += 1
            c_writer.transport.abort()
            return
        try:
            u_reader, u_writer = await asyncio.open_connection(*self.upstream)
        except OSError:
            self.counters.refused += 1
            c_writer.transport.abort()
            return
        self.counters.connections += 1
        task = asyncio.current_task()
        if task is not None:
            self.links.add(task)
        try:
            await asyncio.gather(
                self._pump(c_reader, u_writer, True), self._pump(u_reader, c_writer, False)
            )
        except (ConnectionError, asyncio.CancelledError):
            pass
        finally:
            for w in (c_writer, u_writer):
                w.transport.abort()
            if task is not None:
                self.links.discard(task)

    async def flapper(self) -> None:
        while True:
            f = self.faults
            if f.flap_period_s <= 0 or f.flap_down_s <= 0:
                await asyncio.sleep(0.05)
                continue
            await asyncio.sleep(max(0.0, f.flap_period_s - f.flap_down_s))
            if self.faults.flap_period_s <= 0:
                continue
            self.counters.down_events += 1
            self.counters.down = True
            self.up_event.clear()
            if f.flap_mode == "cut":
                for task in list(self.links):
                    task.cancel()
                    self.counters.cut += 1
            await asyncio.sleep(f.flap_down_s)
            self.up_event.set()
            self.counters.down = False

    def stats(self) -> dict[str, object]:
        self.counters.faults = asdict(self.faults)
        return asdict(self.counters)


async def _control(relay: Relay) -> None:
    loop = asyncio.get_running_loop()
    while True:
        line = await loop.run_in_executor(None, sys.stdin.readline)
        if not line:
            return
        line = line.strip()
        if not line:
            continue
        try:
            cmd = json.loads(line)
            if not isinstance(cmd, dict):
                raise ValueError("expected a JSON object")
            if cmd.pop("stats", False):
                print(json.dumps(relay.stats()), flush=True)
                relay.counters.max_hold_ms = 0.0  # a maximum since the last report
            if cmd:
                relay.faults.update(cmd)
                print(json.dumps({"ok": True, "faults": asdict(relay.faults)}), flush=True)
        except (ValueError, TypeError) as exc:
            print(json.dumps({"ok": False, "error": str(exc)}), flush=True)


def _hostport(text: str) -> tuple[str, int]:
    host, _, port = text.rpartition(":")
    if not host or not port.isdigit():
        raise argparse.ArgumentTypeError(f"{text!r}; expected HOST:PORT")
    return host, int(port)


async def _main(args: argparse.Namespace) -> None:
    relay = Relay(args.upstream, args.seed)
    server = await asyncio.start_server(relay.handle, *args.listen)
    print(
        json.dumps({"ready": True, "listen": list(args.listen), "upstream": list(args.upstream)}),
        flush=True,
    )
    flap = asyncio.create_task(relay.flapper())
    try:
        await _control(relay)
    finally:
        flap.cancel()
        server.close()


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m lab.faultrelay", description=__doc__.split("\n")[0])
    p.add_argument("--listen", type=_hostport, required=True, metavar="HOST:PORT")
    p.add_argument("--upstream", type=_hostport, required=True, metavar="HOST:PORT")
    p.add_argument("--seed", type=int, default=0, help="jitter random seed")
    args = p.parse_args(argv)
    with contextlib.suppress(KeyboardInterrupt):
        asyncio.run(_main(args))
    return 0


if __name__ == "__main__":
    sys.exit(main())
