"""``portcas input``: keyboard / pedal input for tool choice, jaw, energy and commands.

On a terminal it reads single keys (``KEY_HELP``); otherwise (a pedal adapter, a pipe, a test) it
reads lines such as ``left tool hook``, ``left jaw close``, ``right energy on``, ``cvs``,
``camera 5 0 0``, ``reset`` or ``quit``. Each change publishes the instrument's full ``wire.Input`` on
``input/<inst>``. Pure helpers: ``InputState.apply_line`` / ``apply_key``.
"""

from __future__ import annotations

import argparse
import sys
import time
from dataclasses import dataclass, field

from portcas.session import add_zenoh_arguments

TOOLS = ("grasper", "hook", "clipper", "scissors")
KEY_HELP = (
    "keys: tab switch hand | 1 grasper 2 hook 3 clipper 4 scissors | space jaw | e energy | "
    "c CVS time-out | a/d/w/s camera yaw/pitch, z/x zoom, ,/. roll the 30° optic | "
    "f assistant lifts the fundus and the liver's edge | r reset | q quit"
)


@dataclass
class HandInput:
    tool: str = "grasper"
    jaw_closed: bool = False
    energy: bool = False


@dataclass
class InputState:
    """Per-instrument input state; ``apply_*`` return (inst, command, camera_delta) to publish."""

    instruments: tuple[str, ...]
    current: str
    hands: dict[str, HandInput] = field(default_factory=dict)

    def __post_init__(self) -> None:
        for i in self.instruments:
            self.hands.setdefault(i, HandInput())

    def apply_line(self, line: str) -> list[tuple[str, str, tuple[float, float, float]]]:
        """One text command; raises ``ValueError`` naming what was wrong."""
        words = line.strip().lower().split()
        if not words or words[0].startswith("#"):
            return []
        inst = self.current
        if words[0] in self.instruments:
            inst = words.pop(0)
            if not words:
                self.current = inst
                return []
        verb, args = words[0], words[1:]
        h = self.hands[inst]
        if verb == "tool" and len(args) == 1 and args[0] in TOOLS:
            h.tool = args[0]
            h.energy = h.energy and h.tool == "hook"
        elif verb == "jaw" and len(args) == 1 and args[0] in ("close", "open", "toggle"):
            h.jaw_closed = {"close": True, "open": False}.get(args[0], not h.jaw_closed)
        elif verb == "energy" and len(args) == 1 and args[0] in ("on", "off", "toggle"):
            h.energy = {"on": True, "off": False}.get(args[0], not h.energy)
        elif verb == "cvs":
            return [(inst, "cvs_timeout", (0.0, 0.0, 0.0))]
        elif verb == "camera" and len(args) == 3:
            d = tuple(float(x) for x in args)
            return [(inst, "camera", (d[0], d[1], d[2]))]
        elif verb == "roll" and len(args) == 1:
            return [(inst, "scope_roll", (float(args[0]), 0.0, 0.0))]
        elif verb == "assistant":
            return [(inst, "assistant", (0.0, 0.0, 0.0))]
        elif verb == "reset":
            return [(inst, "reset", (0.0, 0.0, 0.0))]
        elif verb == "quit":
            return [(inst, "quit", (0.0, 0.0, 0.0))]
        else:
            raise ValueError(
                f"cannot read {line.strip()!r}; expected '[inst] tool grasper|hook|clipper|scissors', "
                "'[inst] jaw close|open|toggle', '[inst] energy on|off|toggle', 'cvs', 'camera YAW PITCH ZOOM', 'roll DEG', 'assistant', 'reset' or 'quit'"
            )
        return [(inst, "", (0.0, 0.0, 0.0))]

    def apply_key(self, ch: str) -> list[tuple[str, str, tuple[float, float, float]]]:
        if ch == "\t":
            i = self.instruments.index(self.current)
            self.current = self.instruments[(i + 1) % len(self.instruments)]
            return []
        lines = {
            "1": "tool grasper",
            "2": "tool hook",
            "3": "tool clipper",
            "4": "tool scissors",
            " ": "jaw toggle",
            "e": "energy toggle",
            "c": "cvs",
            "q": "quit",
            "r": "reset",
            "a": "camera -5 0 0",
            "d": "camera 5 0 0",
            "w": "camera 0 -3 0",
            "s": "camera 0 3 0",
            "z": "camera 0 0 10",
            "x": "camera 0 0 -10",
            ",": "roll -15",
            ".": "roll 15",
            "f": "assistant",
        }
        return self.apply_line(lines[ch]) if ch in lines else []


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--inst", default=None, help="instrument the keys start on (default: the last one)"
    )
    parser.add_argument(
        "--instruments", default="left,right", help="comma-separated instrument names"
    )
    add_zenoh_arguments(parser)


def _read_keys():  # type: ignore[no-untyped-def]
    import termios
    import tty

    fd = sys.stdin.fileno()
    old = termios.tcgetattr(fd)
    try:
        tty.setcbreak(fd)
        while True:
            ch = sys.stdin.read(1)
            if not ch:
                return
            yield ch
    finally:
        termios.tcsetattr(fd, termios.TCSADRAIN, old)


def run(args: argparse.Namespace) -> int:
    from portcas import wire
    from portcas.errors import ConfigError
    from portcas.session import Node, settings_from_args

    names = tuple(n.strip() for n in args.instruments.split(",") if n.strip())
    if not names:
        raise ConfigError("--instruments is empty; give e.g. left,right")
    for n in names:
        wire.key_input("box", n)  # validates the name
    current = args.inst or names[-1]
    if current not in names:
        raise ConfigError(f"--inst {current!r} is not in --instruments {list(names)}")
    box_id = args.box_id or "box1"
    state = InputState(names, current)
    tty_mode = sys.stdin.isatty()
    with Node("input", box_id, settings_from_args(args)) as node:
        pubs = {n: node.publisher(wire.key_input(box_id, n)) for n in names}
        time.sleep(0.3)
        seq = 0
        if tty_mode:
            print(KEY_HELP, file=sys.stderr)
        source = _read_keys() if tty_mode else iter(sys.stdin)
        for item in source:
            try:
                todo = state.apply_key(item) if tty_mode else state.apply_line(item)
            except ValueError as exc:
                print(f"portcas input: {exc}", file=sys.stderr)
                continue
            for inst, command, delta in todo:
                h = state.hands[inst]
                seq += 1
                msg = wire.Input(
                    box_id,
                    inst,
                    time.time_ns(),
                    seq,
                    h.tool,
                    h.jaw_closed,
                    h.energy,
                    "" if command == "quit" else command,
                    delta,
                )
                node.put(pubs[inst], msg)
                if command == "quit":
                    return 0
        time.sleep(0.2)  # let the last message leave before the session closes
    return 0
