"""``portcas simulator``: the soft-body cholecystectomy simulator service.

Examples::

    portcas simulator --connect tcp/127.0.0.1:7447                 # live: poses + inputs from zenoh
    portcas simulator --gui --scenario crossing_artery               # on a laptop screen
    portcas simulator --offline --script expert --report out/expert  # headless scripted run, no zenoh
    portcas simulator --script careless --over-zenoh --duration 12   # script published like the pipeline
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from portcas.session import add_zenoh_arguments
from services.simulator.anatomy import SCENARIOS
from services.simulator.scripts import SCRIPTS

log = logging.getLogger("portcas.simulator")

SCENARIO_CHOICES = (*SCENARIOS, "random")
SCRIPT_CHOICES = SCRIPTS


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--box", type=Path, metavar="FILE", help="box file (default: the built-in default box)"
    )
    parser.add_argument(
        "--scenario",
        choices=SCENARIO_CHOICES,
        default="normal",
        help="anatomical variant (random: chosen by --seed)",
    )
    parser.add_argument(
        "--seed", type=int, default=0, help="anatomy seed (jitters landmarks, draws strands)"
    )
    parser.add_argument(
        "--assessment",
        action="store_true",
        help="assessment mode: no live criteria, hints, errors or score (all in the report); "
        "default: training (live criteria and hints)",
    )
    view = parser.add_mutually_exclusive_group()
    view.add_argument(
        "--gui",
        action="store_true",
        help="a window with the laparoscope image (the reports' renderer) and the keys",
    )
    view.add_argument("--headless", action="store_true", help="no window (the default)")
    parser.add_argument(
        "--duration",
        type=float,
        metavar="S",
        help="stop after S seconds (default: never, or when the script ends)",
    )
    parser.add_argument(
        "--report", type=Path, metavar="DIR", help="write the session report (JSON, HTML, PNG) here"
    )
    parser.add_argument("--script", choices=SCRIPT_CHOICES, help="play a scripted procedure")
    parser.add_argument(
        "--over-zenoh",
        action="store_true",
        help="publish the script as poses and inputs on zenoh (instead of in-process)",
    )
    parser.add_argument(
        "--script-poses",
        choices=("script", "zenoh"),
        default="script",
        help="zenoh: the script gives only inputs, poses come from tracking (demo)",
    )
    parser.add_argument(
        "--script-time-scale",
        type=float,
        default=1.0,
        metavar="F",
        help="play the script F times slower (e.g. 2 when tracked poses lag)",
    )
    parser.add_argument(
        "--epoch-ns",
        type=int,
        default=None,
        metavar="NS",
        help="script time zero in ns since the Unix epoch (share it with the virtual box)",
    )
    parser.add_argument(
        "--export-script",
        type=Path,
        metavar="DIR",
        help="write the script's trajectory CSV (virtual box file: format) and inputs CSV, exit",
    )
    parser.add_argument(
        "--offline",
        action="store_true",
        help="no zenoh: play --script as fast as possible and exit (tests, reports); "
        "with --gui in real time, to watch",
    )
    parser.add_argument(
        "--json", action="store_true", help="print the session summary as JSON on stdout"
    )
    add_zenoh_arguments(parser)


def _publish_script(script: Any, box: Any, node: Any, stop: threading.Event) -> None:
    """Publish the script's poses and inputs on time through the simulator's own ``Node`` (its
    publishers, congestion control and counters), as a tracked pipeline would."""
    from services.simulator.scripts import script_messages

    pubs: dict[str, Any] = {}
    time.sleep(0.3)  # let the node's subscribers reach the router first
    t0 = time.monotonic()
    for t_s, key, msg in script_messages(script, box):
        if stop.is_set():
            break
        wait = t0 + t_s - time.monotonic()
        if wait > 0:
            time.sleep(wait)
        if key not in pubs:
            pubs[key] = node.publisher(key)
        node.put(pubs[key], msg)


def _play_in_real_time(
    sim: Any,
    script: Any,
    duration_s: float | None,
    gui_keys: Callable[[Any], None],
    on_frame: Callable[[Any], None] | None,
) -> None:
    """Play ``script`` into ``sim`` (a ``Simulator``) one frame per frame period of wall time,
    with the window's keys and image (``gui``), until the script ends or ``duration_s`` passes."""
    from services.simulator.scripts import ScriptPlayer

    player = ScriptPlayer(script)
    frame_s = sim.config.steps_per_frame * sim.config.dt_s
    end_s = script.duration_s + 0.5
    wall_s = float("inf") if duration_s is None else duration_s
    t0_sim = sim.t_s
    t0 = time.monotonic()
    behind = False
    while sim.t_s - t0_sim < end_s and time.monotonic() - t0 < wall_s:
        ahead_s = (sim.t_s - t0_sim) - (time.monotonic() - t0)
        if ahead_s > 0:
            time.sleep(ahead_s)
        elif ahead_s < -1.0 and not behind:
            behind = True
            log.warning(
                "the simulator runs slower than real time (%.1f s behind after %.1f s); the "
                "script plays as fast as this machine steps it",
                -ahead_s,
                sim.t_s - t0_sim,
            )
        gui_keys(sim)
        player.apply(sim, sim.t_s - t0_sim + frame_s)
        sim.frame()
        if on_frame is not None:
            on_frame(sim)


@dataclass(frozen=True)
class SimCommand:
    """One ``portcas simulator`` invocation, validated once from the arguments."""

    box: Any  # portcas.box.Box
    box_id: str
    scenario: str
    seed: int
    mode: str
    gui: bool
    duration_s: float | None
    report: Path | None
    script: str | None
    over_zenoh: bool
    script_poses: str
    script_time_scale: float
    epoch_ns: int | None
    export_script: Path | None
    offline: bool
    json: bool
    zenoh: Any  # portcas.session.ZenohSettings; None offline

    @classmethod
    def from_args(cls, args: argparse.Namespace) -> SimCommand:
        from portcas.box import load_box
        from portcas.errors import ConfigError
        from portcas.session import config_from_namespace, settings_from_args

        if args.duration is not None and not 0 < args.duration <= 86400:
            raise ConfigError(f"--duration {args.duration}; expected 0-86400 seconds")
        if args.offline and not args.script:
            raise ConfigError(
                "--offline needs --script expert|careless|cbd_cut (nothing else drives the tools)"
            )
        if args.export_script is not None and not args.script:
            raise ConfigError("--export-script needs --script expert|careless|cbd_cut")
        if args.gui and sys.platform.startswith("linux") and not os.environ.get("DISPLAY"):
            # Before the scene is built (seconds): the window needs an X display.
            raise ConfigError("--gui needs a display: set DISPLAY, or run without --gui")
        if not 0 < args.script_time_scale <= 100:
            raise ConfigError(f"--script-time-scale {args.script_time_scale}; expected 0-100")
        box = load_box(args.box)
        live = not args.offline and args.export_script is None
        return config_from_namespace(
            cls,
            args,
            box=box,
            box_id=args.box_id or box.id,
            mode="assessment" if args.assessment else "training",
            gui=bool(args.gui),
            duration_s=args.duration,
            zenoh=settings_from_args(args) if live else None,
        )


def run(args: argparse.Namespace) -> int:
    from services.simulator.report import session_summary, write_report
    from services.simulator.scripts import build_script

    cmd = SimCommand.from_args(args)
    if cmd.export_script is not None:
        return export_script(cmd)
    from services.simulator.node import SimulatorNode
    from services.simulator.sim import SimConfig, Simulator

    # The physics is headless in every case: the --gui window shows the shared renderer's image.
    sim = Simulator(
        cmd.box,
        SimConfig(scenario=cmd.scenario, seed=cmd.seed, mode=cmd.mode, prepare_render=True),
    )
    sim_node: SimulatorNode | None = None
    try:
        script = (
            build_script(cmd.script, sim.anatomy, cmd.box).scaled(cmd.script_time_scale)
            if cmd.script
            else None
        )
        sim_node = SimulatorNode(sim, cmd.box_id)
        sim_node.take_screenshots = cmd.report is not None
        stopped = (
            run_offline(cmd, sim_node, script) if cmd.offline else run_live(cmd, sim_node, script)
        )
        sim = sim_node.sim  # a "reset" input replaces the simulator
        if cmd.report is not None and not (cmd.gui and stopped):
            summary = write_report(sim, cmd.report, sim_node.screenshots)  # type: ignore[arg-type]
        else:
            summary = session_summary(sim)
        summary["counters"] = dict(sim_node.counters)
        summary["stopped"] = stopped
        if cmd.json:
            print(json.dumps(summary, indent=2))
    finally:
        (sim_node.sim if sim_node is not None else sim).close()
    return 1 if stopped else 0


def _until_stopped(session: Callable[[], None]) -> str:
    """Run a session; return why it broke off ("" if it ended or was stopped).

    Ctrl-C or SIGTERM (systemd, portcas demo) end the session normally and keep its report, as a
    trainee would expect of a session that was stopped."""
    from services.simulator.physics import SimulationError

    try:
        session()
    except SimulationError as exc:
        log.error("%s", exc)
        return str(exc)
    except (KeyboardInterrupt, SystemExit):
        log.info("stopped; writing the session report")
    return ""


def export_script(cmd: SimCommand) -> int:
    """``--export-script DIR``: the script's trajectory and inputs CSVs (for the virtual box)."""
    from services.simulator.anatomy import build_anatomy
    from services.simulator.scripts import build_script

    assert cmd.script is not None and cmd.export_script is not None
    anatomy = build_anatomy(cmd.scenario, cmd.seed)
    exported = build_script(cmd.script, anatomy, cmd.box).scaled(cmd.script_time_scale)
    traj, ins = exported.write_csv(cmd.export_script)
    out = {"trajectory": str(traj), "inputs": str(ins), "duration_s": exported.duration_s}
    print(json.dumps(out) if cmd.json else f"wrote {traj} and {ins}")
    return 0


def run_offline(cmd: SimCommand, sim_node: Any, script: Any) -> str:
    """``--offline``: play the script without zenoh (as fast as possible, or in real time with
    ``--gui``); returns why it stopped early ("" if it did not)."""
    from portcas.session import install_sigterm
    from services.simulator.node import screenshot_events
    from services.simulator.scripts import run_script
    from services.simulator.window import GUI_HELP, live_view

    sim = sim_node.sim
    shots: dict[str, object] = {}
    seen = [0]

    def on_frame(s: Any) -> None:
        screenshot_events(s, s.task.events[seen[0] :], shots)  # type: ignore[arg-type]
        seen[0] = len(s.task.events)

    if cmd.report is not None:
        shots["start"] = sim.render()
    stopped = ""
    if cmd.gui:
        names = cmd.box.instrument_names
        window, view = live_view(names[-1], names[0])
        print(GUI_HELP, file=sys.stderr)
        install_sigterm()
        try:
            stopped = _until_stopped(
                lambda: _play_in_real_time(
                    sim,
                    script,
                    cmd.duration_s,
                    view,
                    on_frame if cmd.report is not None else None,
                )
            )
        finally:
            window.close()
            sim_node.counters.update(view.counters())
    else:
        run_script(sim, script, on_frame=on_frame if cmd.report is not None else None)
    sim_node.screenshots.update(shots)
    return stopped


def run_live(cmd: SimCommand, sim_node: Any, script: Any) -> str:
    """On zenoh: poses and inputs in, state and events out, until the duration, the script's
    end, Ctrl-C or SIGTERM; returns why it stopped early ("" if it did not)."""
    from portcas.session import Node
    from services.simulator.scripts import ScriptPlayer
    from services.simulator.window import GUI_HELP, LiveView, SimWindow, live_view

    sim = sim_node.sim
    duration = cmd.duration_s
    script_end: Callable[[], bool] | None = None
    if script is not None and duration is None:
        duration = script.duration_s + 1.0
        if cmd.script_poses == "zenoh":
            # Tracked poses arrive late and the pipeline may start late: stop on the
            # script's own clock instead (with a generous wall-clock bound).
            duration = 3.0 * script.duration_s + 30.0
            end_s = script.duration_s - 0.05  # before the loop wraps back to the start

            def script_end() -> bool:
                clock = sim_node.script_clock
                return clock is not None and clock() > end_s

    if script is not None and not cmd.over_zenoh:
        sim_node.player = ScriptPlayer(script, poses=cmd.script_poses == "script")
        if cmd.script_poses == "zenoh":
            # Inputs follow the capture time of the tracked poses (latency-free alignment).
            epoch = cmd.epoch_ns if cmd.epoch_ns is not None else time.time_ns()
            # The virtual box loops a file trajectory with period = last stamp + 1 sample.
            loop_s = script.export_period_s(1.0 / 30.0)
            # Join the cycle under way while the first input that acts (after t = 0, which only
            # sets the tools) is still 0.5 s ahead: the pipeline's first poses may come late.
            first_s = next((i.t_s for i in script.inputs if i.t_s > 0), 0.0)
            sim_node.join_window_s = max(0.3, first_s - 0.5)
            sim_node.script_clock = lambda: sim_node.pose_clock(epoch, loop_s)
        elif cmd.epoch_ns is not None:
            epoch_ns = cmd.epoch_ns
            sim_node.script_clock = lambda: (time.time_ns() - epoch_ns) / 1e9
    keys: LiveView | None = None
    window: SimWindow | None = None
    if cmd.gui:
        names = cmd.box.instrument_names
        window, keys = live_view(names[-1], names[0])
        print(GUI_HELP, file=sys.stderr)
    stop = threading.Event()
    publisher: threading.Thread | None = None
    stopped = ""
    with Node("simulator", cmd.box_id, cmd.zenoh) as node:
        sim_node._reject_cb = lambda reason, key: node.reject(reason, key)
        node.details["scenario"] = sim.anatomy.scenario
        if script is not None and cmd.over_zenoh:
            publisher = threading.Thread(
                target=_publish_script, args=(script, cmd.box, node, stop), daemon=True
            )
            publisher.start()
        try:
            stopped = _until_stopped(
                lambda: sim_node.run(node, duration, stop=script_end, gui_keys=keys)
            )
        finally:
            stop.set()
            if publisher is not None:
                publisher.join(timeout=2.0)
            if window is not None and keys is not None:
                window.close()
                sim_node.counters.update(keys.counters())
    return stopped
