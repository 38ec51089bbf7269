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
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from portcas.session import add_zenoh_arguments

SCENARIO_CHOICES = ("normal", "short_duct", "crossing_artery", "random")
SCRIPT_CHOICES = ("expert", "careless", "cbd_cut")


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
    view = parser.add_mutually_exclusive_group()
    view.add_argument(
        "--gui", action="store_true", help="show the pybullet GUI (laparoscope view, keys)"
    )
    view.add_argument(
        "--headless", action="store_true", help="no window (DIRECT mode; the default)"
    )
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
    with the GUI keys and the laparoscope view, until the script ends or ``duration_s`` passes."""
    from services.simulator.scripts import ScriptPlayer

    player = ScriptPlayer(script)
    frame_s = sim.config.steps_per_frame * sim.config.dt_s
    end_s = script.duration_s + 0.5
    wall_s = float("inf") if duration_s is None else duration_s
    sim.physics.show_camera(sim.camera)
    t0_sim = sim.t_s
    t0 = time.monotonic()
    behind = False
    while sim.t_s - t0_sim < end_s and time.monotonic() - t0 < wall_s:
        ahead_s = (sim.t_s - t0_sim) - (time.monotonic() - t0)
        if ahead_s > 0:
            time.sleep(ahead_s)
        elif ahead_s < -1.0 and not behind:
            behind = True
            logging.getLogger("portcas.simulator").warning(
                "the GUI runs slower than real time (%.1f s behind after %.1f s); the script "
                "plays as fast as this machine draws",
                -ahead_s,
                sim.t_s - t0_sim,
            )
        gui_keys(sim)
        player.apply(sim, sim.t_s - t0_sim + frame_s)
        sim.physics.show_camera(sim.camera)
        sim.frame()
        if on_frame is not None:
            on_frame(sim)


def run(args: argparse.Namespace) -> int:
    from portcas.box import load_box
    from portcas.errors import ConfigError
    from portcas.session import Node, install_sigterm, settings_from_args
    from services.simulator.node import GUI_HELP, SimulatorNode, gui_key_handler, screenshot_events
    from services.simulator.physics import SimulationError
    from services.simulator.report import session_summary, write_report
    from services.simulator.scripts import ScriptPlayer, build_script, run_script
    from services.simulator.sim import SimConfig, Simulator

    if args.duration is not None and not 0 < args.duration <= 86400:
        raise ConfigError(f"--duration {args.duration}; expected 0-86400 seconds")
    if args.offline and not args.script:
        raise ConfigError(
            "--offline needs --script expert|careless|cbd_cut (nothing else drives the tools)"
        )
    box = load_box(args.box)
    box_id = args.box_id or box.id
    if args.export_script is not None:
        from services.simulator.anatomy import build_anatomy

        if not args.script:
            raise ConfigError("--export-script needs --script expert|careless|cbd_cut")
        anatomy = build_anatomy(args.scenario, args.seed)
        exported = build_script(args.script, anatomy, box).scaled(args.script_time_scale)
        traj, ins = exported.write_csv(args.export_script)
        out = {"trajectory": str(traj), "inputs": str(ins), "duration_s": exported.duration_s}
        print(json.dumps(out) if args.json else f"wrote {traj} and {ins}")
        return 0
    sim = Simulator(box, SimConfig(scenario=args.scenario, seed=args.seed, gui=bool(args.gui)))
    sim_node: SimulatorNode | None = None
    try:
        script = (
            build_script(args.script, sim.anatomy, box).scaled(args.script_time_scale)
            if args.script
            else None
        )
        sim_node = SimulatorNode(sim, box_id)
        sim_node.take_screenshots = args.report is not None
        stopped = ""
        if args.offline:
            assert script is not None
            shots: dict[str, object] = {}

            seen = [0]

            def on_frame(s: Simulator) -> None:
                screenshot_events(s, s.task.events[seen[0] :], shots)  # type: ignore[arg-type]
                seen[0] = len(s.task.events)

            if args.report is not None:
                shots["start"] = sim.render()
            if args.gui:
                names = box.instrument_names
                print(GUI_HELP, file=sys.stderr)
                install_sigterm()
                try:
                    _play_in_real_time(
                        sim,
                        script,
                        args.duration,
                        gui_key_handler(names[-1], names[0]),
                        on_frame if args.report is not None else None,
                    )
                except SimulationError as exc:
                    stopped = str(exc)
                    logging.getLogger("portcas.simulator").error("%s", exc)
                except (KeyboardInterrupt, SystemExit):
                    logging.getLogger("portcas.simulator").info(
                        "stopped; writing the session report"
                    )
            else:
                run_script(sim, script, on_frame=on_frame if args.report is not None else None)
            sim_node.screenshots.update(shots)  # type: ignore[arg-type]
        else:
            settings = settings_from_args(args)
            duration = args.duration
            script_end: Callable[[], bool] | None = None
            if script is not None and duration is None:
                duration = script.duration_s + 1.0
                if args.script_poses == "zenoh":
                    # Tracked poses arrive late and the pipeline may start late: stop on the
                    # script's own clock instead (with a generous wall-clock bound).
                    duration = 3.0 * script.duration_s + 30.0
                    end_s = script.duration_s - 0.05  # before the loop wraps back to the start

                    def script_end() -> bool:
                        clock = sim_node.script_clock
                        return clock is not None and clock() > end_s

            stop = threading.Event()
            publisher: threading.Thread | None = None  # --over-zenoh: started with the node
            if script is not None and not args.over_zenoh:
                sim_node.player = ScriptPlayer(script, poses=args.script_poses == "script")
                if args.script_poses == "zenoh":
                    # Inputs follow the capture time of the tracked poses (latency-free alignment).
                    epoch = int(args.epoch_ns) if args.epoch_ns is not None else time.time_ns()
                    # The virtual box loops a file trajectory with period = last stamp + 1 sample.
                    loop_s = script.export_period_s(1.0 / 30.0)
                    sim_node.script_clock = lambda: sim_node.pose_clock(epoch, loop_s)
                elif args.epoch_ns is not None:
                    epoch = int(args.epoch_ns)
                    sim_node.script_clock = lambda: (time.time_ns() - epoch) / 1e9
            keys = None
            if args.gui:
                names = box.instrument_names
                keys = gui_key_handler(names[-1], names[0])
                sim.physics.show_camera(sim.camera)
                print(GUI_HELP, file=sys.stderr)
            with Node("simulator", box_id, settings) as node:
                sim_node._reject_cb = lambda reason, key: node.reject(reason, key)
                node.details["scenario"] = sim.anatomy.scenario
                if script is not None and args.over_zenoh:
                    publisher = threading.Thread(
                        target=_publish_script, args=(script, box, node, stop), daemon=True
                    )
                    publisher.start()
                try:
                    sim_node.run(node, duration, stop=script_end, gui_keys=keys)
                except SimulationError as exc:
                    stopped = str(exc)
                    logging.getLogger("portcas.simulator").error("%s", exc)
                except (KeyboardInterrupt, SystemExit):
                    # Ctrl-C or SIGTERM (systemd, portcas demo): end the session and keep its
                    # report, as a trainee would expect of a session that was stopped.
                    logging.getLogger("portcas.simulator").info(
                        "stopped; writing the session report"
                    )
                finally:
                    stop.set()
                    if publisher is not None:
                        publisher.join(timeout=2.0)
        sim = sim_node.sim  # a "reset" input replaces the simulator
        if args.report is not None and not (args.gui and stopped):
            summary = write_report(sim, args.report, sim_node.screenshots)  # type: ignore[arg-type]
        else:
            summary = session_summary(sim)
        summary["counters"] = dict(sim_node.counters)
        summary["stopped"] = stopped
        if args.json:
            print(json.dumps(summary, indent=2))
    finally:
        (sim_node.sim if sim_node is not None else sim).close()
    return 1 if stopped else 0
