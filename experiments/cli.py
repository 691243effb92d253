"""fleetmap: multi-robot collaborative mapping and exploration over Zenoh.

The `fleetmap` command and its subcommands. Heavy imports live inside the subcommands so
--help is instant.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path

from fleetmap.sim.config import LOG_POSES
from fleetmap.transport.settings import ROS2_DISTROS


def parse_poses(text: str) -> list[tuple[float, float, float]]:
    """ "x,y,yaw;x,y,yaw" -> poses (metres, radians)."""
    poses = []
    for part in filter(None, (p.strip() for p in text.split(";"))):
        vals = part.split(",")
        if len(vals) != 3:
            raise argparse.ArgumentTypeError(f"pose {part!r} must be x,y,yaw")
        try:
            poses.append(tuple(float(v) for v in vals))
        except ValueError as e:
            raise argparse.ArgumentTypeError(f"pose {part!r}: {e}") from e
    if not poses:
        raise argparse.ArgumentTypeError("no poses given")
    return poses


class _Help(argparse.HelpFormatter):
    """Help whose {placeholders} name the registries' choices and the configuration's defaults,
    filled only when help is shown (reading the registries loads numpy), and that shows the
    default of every flag that has one."""

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        if "{" in text:
            text = text.format_map(_help_values()).replace("%", "%%")
        shown = action.default not in (None, False, argparse.SUPPRESS) and "default" not in text
        return f"{text} (default: %(default)s)" if shown else text


def _parser_class() -> type[argparse.ArgumentParser]:
    class Parser(argparse.ArgumentParser):
        def __init__(self, *args, **kwargs):
            kwargs.setdefault("formatter_class", _Help)
            super().__init__(*args, **kwargs)

    return Parser


def _help_values() -> dict:
    from fleetmap.experiments.config import RunConfig
    from fleetmap.merger.strategies import available_strategies
    from fleetmap.sim.config import BUILTIN_WORLDS
    from fleetmap.transport.encodings import ENCODINGS

    config = RunConfig()
    return {
        "worlds": ", ".join(BUILTIN_WORLDS),
        "strategies": ", ".join(available_strategies()),
        "encodings": ", ".join(ENCODINGS),
        "robots": len(config.run.robots),
        **{t: getattr(config, t) for t in ("run", "sim", "agent", "merger", "link")},
    }


def _build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="fleetmap", description=__doc__.splitlines()[0], formatter_class=_Help
    )
    p.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    sub = p.add_subparsers(dest="command", required=True, parser_class=_parser_class())

    run = sub.add_parser("run", help="robots explore a world; outputs into --out")
    run.add_argument("--config", type=Path, help="run configuration TOML")
    run.add_argument(
        "--world", help="a built-in world ({worlds}) or a map YAML (default: {sim.world})"
    )
    run.add_argument("--robots", type=int, help="number of robots (default: {robots})")
    run.add_argument(
        "--seed", type=int, help="seeds the world, starts, noise and links (default: {run.seed})"
    )
    run.add_argument(
        "--starts",
        type=parse_poses,
        help='world-frame poses "x,y,yaw;..." (default: seeded, at a depot)',
    )
    run.add_argument(
        "--max-sim-time",
        type=float,
        help="end the run after this [s] (default: {sim.max_sim_time_s})",
    )
    run.add_argument(
        "--spread-starts",
        action="store_true",
        help="seeded starts far apart instead of together at a depot",
    )
    run.add_argument(
        "--unknown-starts",
        action="store_true",
        help="the merger aligns the robots' maps (no start poses given)",
    )
    run.add_argument(
        "--perfect-odometry",
        action="store_true",
        help="exact odometry and no local SLAM (the default, as in the Python "
        "API and sweeps, is noisy odometry, sim.odometry_alphas, corrected "
        "by scan matching and loop closure)",
    )
    run.add_argument(
        "--strategy", help="assignment strategy: {strategies} (default: {merger.strategy})"
    )
    run.add_argument(
        "--encoding", help="map deltas on the wire: {encodings} (default: {run.encoding})"
    )
    run.add_argument(
        "--link-cap",
        type=float,
        metavar="KBPS",
        help="link cap per robot and direction, kB/s of payload + overhead (default: unlimited)",
    )
    run.add_argument(
        "--link-loss",
        type=float,
        metavar="P",
        help="message loss probability (default: {link.loss})",
    )
    run.add_argument(
        "--link-latency",
        type=float,
        metavar="S",
        help="link latency [s] (default: {link.latency_s})",
    )
    run.add_argument(
        "--link-range",
        type=float,
        metavar="M",
        help="robots reach the base station within this distance [m] (default: anywhere)",
    )
    run.add_argument(
        "--line-of-sight",
        action="store_true",
        help="with --link-range: walls between robot and base cut the link",
    )
    run.add_argument(
        "--out", type=Path, help="output folder (default: the config's run.out_dir, else out)"
    )
    run.add_argument(
        "--faults",
        metavar="SPEC",
        help='nodes that crash: "r1@60" (r1\'s agent at 60 s of sim time), '
        '"r1@60,r2@90"; "r1@60+30": started again 30 s later, resumed from the '
        'merger\'s copy of its map; "merger@60": the merger, started again, '
        "rebuilds the map from the agents' snapshots",
    )
    run.add_argument(
        "--joins",
        metavar="SPEC",
        help='robots that join late: "r2@120" (r2 enters at 120 s of sim time), "r2@60,r3@90"',
    )
    run.add_argument(
        "--ros2",
        metavar="ENDPOINT",
        help="publish /map, /map_updates and /<robot>/pose as ROS 2 topics to the "
        "rmw_zenohd at ENDPOINT, e.g. tcp/127.0.0.1:7447 (needs fleetmap[ros2])",
    )
    run.add_argument(
        "--realtime",
        action="store_true",
        help="pace the ticks to the wall clock (a demo; the same results)",
    )
    _rerun_argument(run)
    run.add_argument("--quiet", action="store_true", help="no progress line")
    _network_arguments(run)
    run.add_argument("--run-id", help="the run's id (robots on other hosts join by it)")
    run.add_argument(
        "--only",
        metavar="NODES",
        help="start only these here: sim,merger and any robot ids; the other "
        "robots join through --router from their hosts",
    )

    sw = sub.add_parser("sweep", help="every combination of a scenario's axes; resumable")
    sw.add_argument("scenario", nargs="?", type=Path, help="scenario TOML ([base], [axes])")
    sw.add_argument("--jobs", type=int, help="runs at a time (default: one per two cores)")
    sw.add_argument("--out", type=Path, help="sweep folder (default out/sweeps/<scenario>)")
    sw.add_argument("--shard", default="1/1", help="K/N: run only the K-th of N slices")
    sw.add_argument(
        "--collect",
        nargs="+",
        type=Path,
        metavar="DIR",
        help="merge these sweep folders (shards) into --out instead of running; "
        "with SCENARIO, folders of parts of it (sub-scenarios)",
    )
    sw.add_argument("--no-plots", action="store_true", help="tables only")
    sw.add_argument("--quiet", action="store_true", help="no progress bar")

    score = sub.add_parser("score", help="score a map YAML against a world's truth")
    score.add_argument("map", type=Path, help="map YAML (map_server format)")
    score.add_argument("--run", type=Path, help="a run folder (truth, starts, frame from it)")
    score.add_argument("--truth", type=Path, help="truth map YAML")
    score.add_argument("--starts", type=parse_poses, help='true start poses "x,y,yaw;..."')
    score.add_argument(
        "--frame", type=lambda s: parse_poses(s)[0], help="the map frame in the world, x,y,yaw"
    )
    score.add_argument("--robot-radius", type=float, default=0.2, help="[m]")

    for name, what in (("pause", "pause"), ("resume", "resume")):
        control = sub.add_parser(
            name,
            help=f"{what} exploration of a running fleet (robots stop where they are)"
            if name == "pause"
            else f"{what} exploration of a paused fleet",
        )
        control.add_argument(
            "run", type=Path, metavar="RUN", help="the run's folder (or its config.toml)"
        )
        control.add_argument(
            "--wait", type=float, default=30.0, help="wall time [s] to wait for the merger"
        )

    figure = sub.add_parser(
        "figure", help="the maps of finished runs side by side, with a legend, scale and captions"
    )
    figure.add_argument("runs", nargs="+", type=Path, metavar="RUN", help="run folders")
    figure.add_argument(
        "--out", type=Path, default=Path("figure.png"), help="the figure (PNG; an SVG beside it)"
    )
    figure.add_argument(
        "--titles", help="comma-separated titles, one per run (default: the folders' names)"
    )

    rp = sub.add_parser(
        "replay", help="a real CARMEN log split into N robots, or a ROS 2 bag's robots"
    )
    rp.add_argument(
        "log",
        help="a CARMEN log (.log or .log.gz), a log of the carmen dataset by name: intel, "
        "aces, freiburg-079, ...; or a ROS 2 bag (.mcap or rosbag2 folder): each LaserScan "
        "topic <ns>/scan a robot, with its Odometry <ns>/odom",
    )
    rp.add_argument(
        "--robots",
        type=int,
        help="a CARMEN log's consecutive segments, one robot each (default 3); a bag has its own",
    )
    rp.add_argument(
        "--poses",
        choices=LOG_POSES,
        default="corrected",
        help="the log's corrected poses (a bag's <ns>/ground_truth); its odometry, corrected "
        "by scan matching; or odometry that drifts along the corrected poses with the sim's "
        "odometry noise (sim.odometry_alphas, seeded by run.seed), corrected by scan matching",
    )
    rp.add_argument("--config", type=Path, help="run configuration TOML")
    rp.add_argument("--out", type=Path, default=Path("out-replay"), help="output folder")
    _rerun_argument(rp)
    rp.add_argument("--quiet", action="store_true", help="no progress line")

    ex = sub.add_parser(
        "export",
        help="a run's map as a map_server map, in its frame or the "
        "world's, trinary or with probabilities; or the run as a ROS 2 bag (--mcap)",
    )
    ex.add_argument("run_dir", type=Path, help="a finished run folder")
    target = ex.add_mutually_exclusive_group(required=True)
    target.add_argument("--out", type=Path, help="map YAML to write (and its .pgm)")
    target.add_argument(
        "--mcap",
        type=Path,
        help="a ROS 2 bag (MCAP) to write: maps, scans, odometry, poses, TF, markers "
        "(scans and maps over time need a run with run.record_mcap or sim.record_scans)",
    )
    ex.add_argument(
        "--distro",
        choices=ROS2_DISTROS,
        default="jazzy",
        help="the ROS 2 distribution of the bag's message definitions (--mcap)",
    )
    ex.add_argument("--robot", help="that robot's own map instead of the merged one")
    ex.add_argument(
        "--frame",
        choices=("own", "world"),
        default="own",
        help="own: the map's frame (merged: global; robot: its start); world: "
        "resampled into the world frame",
    )
    ex.add_argument(
        "--mode",
        choices=("trinary", "scale"),
        default="trinary",
        help="trinary classes, or occupancy probabilities (map_server scale)",
    )

    bench = sub.add_parser("bench", help="benchmarks; prints one JSON object")
    bench.add_argument(
        "--run-seconds", type=float, default=120.0, help="sim time of the run measured [s]"
    )
    bench.add_argument("--robots", type=int, default=4, help="robots of the run measured")
    bench.add_argument(
        "--out", type=Path, default=Path("out-bench"), help="folder of the measured runs"
    )

    for role in ("sim", "merger", "agent"):
        node = sub.add_parser(
            role,
            help=f"the {role} node (started by run, or by hand on "
            "another host with --router and --run-id)",
        )
        node.add_argument(
            "--config",
            type=Path,
            help="the run's configuration (else fetched from the run's sim through --router)",
        )
        if role != "sim":
            _network_arguments(node)
            node.add_argument("--run-id", help="with --router: the run to join")
            node.add_argument(
                "--out",
                type=Path,
                default=Path("out"),
                help="with --router: where this node writes its outputs",
            )
        if role == "agent":
            node.add_argument("--id", required=True, help="robot id")
            node.add_argument(
                "--resume",
                action="store_true",
                help="its agent crashed earlier in the run: take the robot up "
                "from the merger's copy of its map and its last pose",
            )
        if role == "merger":
            node.add_argument(
                "--restart",
                action="store_true",
                help="started again after the crash run.faults asks for: "
                "rebuild the layers from the agents' snapshots",
            )
            node.add_argument(
                "--monitored",
                action="store_true",
                help="a monitor follows the map stream (started by run): wait "
                "for its subscription before reporting ready",
            )

    data = sub.add_parser("data", help="the real datasets the tests and studies use")
    data_sub = data.add_subparsers(dest="data_command", required=True)
    data_sub.add_parser("list", help="what exists, its licence and citation, what is present")
    fetch = data_sub.add_parser("fetch", help="download datasets, each file's SHA-256 checked")
    fetch.add_argument("names", nargs="*", metavar="NAME", help="datasets (default: all)")
    fetch.add_argument(
        "--dir", type=Path, help="data root to fill (default: the user cache, ~/.cache/fleetmap)"
    )
    fetch.add_argument(
        "--mirror",
        metavar="URL",
        help="fetch from a copy of a data root served at URL, not upstream",
    )

    router = sub.add_parser("router", help="a Zenoh router for nodes on several machines")
    router.add_argument("--listen", default="tcp/0.0.0.0:7447", help="endpoint to listen on")
    router.add_argument(
        "--config",
        type=Path,
        help="a run configuration: admit only its nodes ([network] "
        "credentials and/or tls_dir) and enforce its access rules",
    )
    router.add_argument(
        "--write",
        type=Path,
        metavar="JSON5",
        help="write the router's Zenoh configuration there (for a stock "
        "zenohd -c JSON5) instead of running it",
    )

    creds = sub.add_parser("credentials", help="a password file for a run's nodes (mode 0600)")
    creds.add_argument("--out", type=Path, required=True, help="file to write")
    creds.add_argument("--robots", default="r0,r1,r2", help="robot ids, comma separated")

    certs = sub.add_parser(
        "certs", help="a certificate authority and a TLS certificate per node of a run"
    )
    certs.add_argument("--out", type=Path, required=True, help="folder to write")
    certs.add_argument("--robots", default="r0,r1,r2", help="robot ids, comma separated")
    certs.add_argument(
        "--hosts",
        default="localhost,127.0.0.1",
        help="names and addresses the router is reached at, comma separated",
    )
    return p


def _rerun_argument(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--rerun",
        nargs="+",
        metavar="MODE",
        type=str,
        default=["off"],
        help="record it for the rerun viewer (needs pip install 'fleetmap[rerun]'): save to "
        "OUT/recording.rrd; spawn a viewer; connect [ADDRESS] to a viewer elsewhere "
        "(rerun+http://HOST:9876/proxy); serve the web viewer on this machine (port 9090, "
        "the recording on 9876)",
    )


def _network_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--router",
        metavar="ENDPOINT",
        help="join the run through this Zenoh router, e.g. tcp/10.0.0.1:7447",
    )
    parser.add_argument(
        "--credentials", type=Path, help="the run's password file (fleetmap credentials)"
    )
    parser.add_argument("--tls-dir", type=Path, help="the run's certificates (fleetmap certs)")


def _network_overrides(args) -> dict:
    """[network] fields given by --router, --credentials and --tls-dir."""
    network: dict = {}
    if args.router:
        network["router"] = args.router
    if args.credentials:
        network["credentials"] = str(args.credentials.resolve())
    if args.tls_dir:
        network["tls_dir"] = str(args.tls_dir.resolve())
    return network


def _joining_network(args) -> dict:
    """[network] of a node joining a run from another host: --router, and its credentials
    and certificates if given (else an open router)."""
    network = {"credentials": "", "access_control": False, **_network_overrides(args)}
    if network["credentials"] or network.get("tls_dir"):
        network["access_control"] = True
    return network


# Commands whose --out is a folder they write into.
_OUT_FOLDERS = {"run", "replay", "sweep", "bench", "certs", "agent", "merger"}


def _check_out_folder(args) -> None:
    out = getattr(args, "out", None)
    if args.command in _OUT_FOLDERS and out is not None and out.exists() and not out.is_dir():
        raise ValueError(f"--out {out} is a file: give a folder to write the outputs into")


def _check_world(spec: str) -> None:
    """A world a run can load: a built-in name, a data: path, or a map file that exists."""
    from fleetmap.sim.config import BUILTIN_WORLDS

    if spec in BUILTIN_WORLDS or spec.startswith("data:"):
        return
    path = Path(spec)
    if path.suffix.lower() not in (".yaml", ".yml", ".png", ".pgm"):
        raise ValueError(
            f"sim.world {spec!r} is neither a built-in world "
            f"({', '.join(BUILTIN_WORLDS)}) nor a map YAML"
        )
    if not path.exists():
        raise ValueError(f"sim.world: {path} does not exist")


def _rerun_mode(words: list[str]) -> str:
    """--rerun MODE [ADDRESS] as the recorder's mode string ("connect ADDRESS")."""
    from fleetmap.experiments.recorder import check_mode

    if len(words) > 2 or (len(words) == 2 and words[0] != "connect"):
        raise ValueError(f"--rerun {' '.join(words)}: only connect takes an address")
    return check_mode(" ".join(words))


def _ids(text: str) -> list[str]:
    return [t.strip() for t in text.split(",") if t.strip()]


def main(argv: list[str] | None = None) -> int:
    args = _build_parser().parse_args(argv)
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.INFO,
        format="%(asctime)s %(name)s %(levelname)s %(message)s",
    )
    try:
        _check_out_folder(args)
        return _COMMANDS[args.command](args)
    except ValueError as e:
        print(f"fleetmap {args.command}: error: {e}", file=sys.stderr)
        return 2
    except OSError as e:  # a file or folder the command was given or writes
        print(f"fleetmap {args.command}: error: {e}", file=sys.stderr)
        return 2
    except RuntimeError as e:
        print(f"fleetmap {args.command}: failed: {e}", file=sys.stderr)
        return 1


def _cmd_run(args) -> int:
    from fleetmap.experiments.config import load_config
    from fleetmap.transport.settings import robot_names

    overrides: dict = {} if args.out is None else {"out_dir": str(args.out)}
    sim: dict = {}
    if args.seed is not None:
        overrides["seed"] = args.seed
    if args.robots is not None:
        overrides["robots"] = robot_names(args.robots, "--robots")
    if args.starts is not None:
        overrides["starts"] = [list(s) for s in args.starts]
    if args.world is not None:
        sim["world"] = args.world
    if args.max_sim_time is not None:
        sim["max_sim_time_s"] = args.max_sim_time
    if args.realtime:
        sim["realtime"] = True
    agent: dict = {}
    if args.unknown_starts:
        overrides["known_starts"] = False
    if args.spread_starts:
        overrides["start_layout"] = "spread"
    if args.encoding:
        overrides["encoding"] = args.encoding
    if args.faults:
        overrides["faults"] = [f.strip() for f in args.faults.split(",") if f.strip()]
    if args.joins:
        overrides["joins"] = [f.strip() for f in args.joins.split(",") if f.strip()]
    if args.ros2:
        overrides["ros2_router"] = args.ros2
    if args.perfect_odometry:
        sim["perfect_odometry"] = True
        agent["scan_matching"] = False
    merger = {"strategy": args.strategy} if args.strategy else {}
    cap = None if args.link_cap is None else args.link_cap * 1000.0  # kB/s -> B/s
    link = {
        key: value
        for key, value in (
            ("cap_bytes_per_s", cap),
            ("loss", args.link_loss),
            ("latency_s", args.link_latency),
            ("range_m", args.link_range),
            ("line_of_sight", args.line_of_sight or None),
        )
        if value is not None
    }
    if args.run_id:
        overrides["run_id"] = args.run_id
    only = tuple(_ids(args.only)) if args.only else None
    # Validate before the run's heavy imports, so a wrong setting answers at once.
    tables = {
        "run": overrides,
        "sim": sim,
        "agent": agent,
        "merger": merger,
        "link": link,
        "network": _network_overrides(args),
    }
    config = load_config(args.config).replace(**{t: v for t, v in tables.items() if v})
    _check_world(config.sim.world)
    from fleetmap.experiments.api import run

    result = run(config, progress=not args.quiet, rerun=_rerun_mode(args.rerun), only=only)
    m = result.metrics
    q = m["map_quality"]
    print(
        f"end: {m['end_reason']} at {m['sim_time_s']:.1f} s sim ({m['realtime_factor']:.1f}x "
        f"real time); coverage {q['coverage']:.3f}, occupied precision "
        f"{q['occ_precision']:.3f}, wall recall {q['wall_recall']:.3f}, false free "
        f"{q['false_free']:.4f}"
    )
    recording = result.out_dir / "recording.rrd"
    also = f"  recording: {recording}" if args.rerun == ["save"] else ""
    print(f"map: {result.map_yaml}  metrics: {result.metrics_json}{also}")
    if args.rerun == ["serve"]:
        _keep_serving()
    return 0


def _keep_serving() -> None:
    """A served recording lives as long as this process: keep it up for the browsers
    watching until the user ends it."""
    import time

    print("the recording stays served (web viewer on port 9090 unless RERUN_WEB_PORT); Ctrl-C ends")
    try:
        while True:
            time.sleep(1.0)
    except KeyboardInterrupt:
        pass


def _cmd_sweep(args) -> int:
    from fleetmap.experiments.sweep import collect, load_scenario, parse_shard, run_sweep

    if args.collect:
        if args.out is None:
            raise ValueError("--collect DIR... needs --out")
        whole = load_scenario(args.scenario) if args.scenario is not None else None
        result = collect(args.collect, args.out, plots=not args.no_plots, scenario=whole)
    else:
        if args.scenario is None:
            raise ValueError("give a scenario TOML (or --collect DIR...)")
        scenario = load_scenario(args.scenario)
        out = args.out or Path("out") / "sweeps" / scenario.name
        result = run_sweep(
            scenario,
            out,
            args.jobs,
            parse_shard(args.shard),
            progress=not args.quiet,
            plots=not args.no_plots,
        )
    print(f"{len(result.rows)} runs in {result.results_csv}; summary {result.summary_csv}")
    if result.failed:
        print(
            f"{len(result.failed)} runs failed (see {result.out_dir / 'failed.json'}); "
            "rerun the same command to retry them",
            file=sys.stderr,
        )
        return 1
    return 0


def _cmd_replay(args) -> int:
    from fleetmap.experiments.config import config_sets, load_config
    from fleetmap.experiments.data import carmen_log
    from fleetmap.experiments.replay import replay

    config = load_config(args.config).replace(run={"out_dir": str(args.out)})
    # A config file that sets agent.scan_matching decides it; else only odometry poses match.
    matching = (
        config.agent.scan_matching if config_sets(args.config, "agent", "scan_matching") else None
    )
    m = replay(
        config,
        carmen_log(args.log),
        args.robots,
        args.poses,
        progress=not args.quiet,
        scan_matching=matching,
        rerun=_rerun_mode(args.rerun),
    ).metrics
    if m["has_reference"]:
        segs = "; ".join(
            f"{r}: {s['error_m']} m {s['error_deg']} deg" for r, s in m["segments"].items()
        )
        print(
            f"segments {segs}; occupied agreement {m['occupied_agreement']:.3f}, free agreement "
            f"{m['free_agreement']:.3f}, reference covered {m['reference_covered']:.3f}"
        )
        if m["matcher"] is not None:
            print(f"pose estimates ({m['matcher']} matcher): {_trajectory_line(m['segments'])}")
    else:
        merged = [r for r, s in m["segments"].items() if s["merged_at_s"] is not None]
        print(f"merged: {', '.join(merged) or 'none'} (no ground truth: nothing scored)")
    print(f"map: {args.out / 'map.yaml'}  metrics: {args.out / 'metrics.json'}")
    return 0


def _trajectory_line(segments: dict) -> str:
    """Each segment's ATE, of the pose it held at each scan and of its final pose graph, in its
    start frame and aligned."""
    parts = []
    for r, s in segments.items():
        online, graph = s["trajectory"], s.get("graph_trajectory")
        if online is None:
            continue
        text = f"{r}: ATE {_ate_text(online)}"
        if graph is not None:
            text += f" (final graph {_ate_text(graph)})"
        parts.append(text)
    return "; ".join(parts) or "none scored"


def _ate_text(errors: dict) -> str:
    aligned = errors.get("ate_aligned_rmse_m")
    text = f"{errors['ate_rmse_m']:.3f} m"
    return text if aligned is None else f"{text}, aligned {aligned:.3f} m"


def _cmd_data(args) -> int:
    from fleetmap.experiments import data

    if args.data_command == "fetch":
        dest = args.dir or data.cache_dir()
        got = data.fetch(args.names, dest, args.mirror)
        print(
            f"{sum(got.values())} files downloaded into {dest} "
            f"({', '.join(f'{n}: {k}' for n, k in got.items())}); the rest were there"
        )
        return 0
    try:
        root = data.data_dir()
    except ValueError as e:
        root, where = None, str(e)
    else:
        where = f"data folder: {root}"
    print(where)
    for d in data.DATASETS.values():
        have = data.present(d, root) if root else 0
        state = (
            "present"
            if have == len(d.files)
            else (f"missing: fleetmap data fetch {d.name}" + (f" --dir {root}" if root else ""))
        )
        print(
            f"\n{d.name}  {have}/{len(d.files)} files, {state}\n  {d.about}\n"
            f"  licence: {d.licence}\n  cite: {d.citation}"
        )
    return 0


def _cmd_control(args, paused: bool) -> int:
    from fleetmap.experiments.config import load_config
    from fleetmap.transport.bus import send_control

    path = args.run / "config.toml" if args.run.is_dir() else args.run
    if not path.is_file():
        raise ValueError(f"{path}: no such file (give a running run's folder)")
    c = load_config(path)
    send_control(c.run.run_id, c.run.hub, c.network, paused, args.wait)
    print(f"run {c.run.run_id}: exploration {'paused' if paused else 'resumed'}")
    return 0


def _cmd_figure(args) -> int:
    from fleetmap.experiments.figures import run_picture, write_runs_figure

    titles = [t.strip() for t in args.titles.split(",")] if args.titles else None
    if titles is not None and len(titles) != len(args.runs):
        raise ValueError(f"--titles: {len(titles)} titles for {len(args.runs)} runs")
    pictures = [run_picture(r) for r in args.runs]
    files = write_runs_figure(args.out, pictures, titles or [r.name for r in args.runs])
    print("figure: " + ", ".join(map(str, files)))
    return 0


def _cmd_score(args) -> int:
    from fleetmap.experiments.scoring_cli import score_files

    print(
        json.dumps(
            score_files(args.map, args.run, args.truth, args.starts, args.frame, args.robot_radius),
            indent=2,
        )
    )
    return 0


def _cmd_export(args) -> int:
    if args.mcap is not None:
        from fleetmap.experiments.bag import write_bag

        counts = write_bag(args.run_dir, args.mcap, args.distro)
        print(json.dumps({"bag": str(args.mcap), "messages": counts}, indent=2))
        return 0
    from fleetmap.experiments.export import export_map

    print(
        json.dumps(export_map(args.run_dir, args.out, args.robot, args.frame, args.mode), indent=2)
    )
    return 0


def _cmd_bench(args) -> int:
    from fleetmap.experiments.bench import run_benchmarks

    print(json.dumps(run_benchmarks(args.out, args.run_seconds, args.robots), indent=2))
    return 0


def _node_config(args):
    """A node's configuration: its --config file, or the run's as its sim serves it, joined
    through --router (this host's [network] and output folder replace the sim's)."""
    from fleetmap.experiments.config import load_config

    if args.config is not None:
        return load_config(args.config)
    if not getattr(args, "router", None) or not getattr(args, "run_id", None):
        raise ValueError("a node needs --config, or --router and --run-id to fetch the run's")
    from fleetmap.experiments.config import config_from_toml, write_config
    from fleetmap.transport.network import NetworkSettings, fetch_config

    network = _joining_network(args)
    node_id = getattr(args, "id", None) or args.command
    text = fetch_config(args.run_id, node_id, NetworkSettings(**network))
    config = config_from_toml(text, f"the configuration of run {args.run_id}")
    config = config.replace(network=network, run={"out_dir": str(args.out)})
    args.out.mkdir(parents=True, exist_ok=True)
    write_config(config, args.out / f"config-{node_id}.toml")
    return config


def _cmd_sim(args) -> int:
    from fleetmap.sim.node import run_sim

    c = _node_config(args)
    # With a coverage stop the sim waits for the monitor's verdict on each map update.
    verdict_every = c.merger.map_every_ticks(c.sim.tick_s) if c.run.stop_at_coverage > 0 else 0
    return run_sim(c.run, c.sim, verdict_every, c.link, c.network, args.config.read_text())


def _cmd_merger(args) -> int:
    from fleetmap.merger.node import run_merger

    c = _node_config(args)
    return run_merger(
        c.run,
        c.merger,
        c.sim.tick_s,
        c.link,
        restart=args.restart,
        monitored=args.monitored,
        network=c.network,
    )


def _cmd_agent(args) -> int:
    from fleetmap.agents.node import run_agent

    c = _node_config(args)
    return run_agent(
        c.run,
        c.agent,
        args.id,
        c.sim.tick_s,
        c.sim.scan_every_ticks,
        c.link,
        c.network,
        resume=args.resume,
    )


def _cmd_router(args) -> int:
    from fleetmap.experiments.config import load_config
    from fleetmap.transport.bus import run_router
    from fleetmap.transport.keys import Keys
    from fleetmap.transport.network import OPEN, router_config

    if args.config is None:
        conf = router_config(OPEN, [args.listen], None, ())
    else:
        c = load_config(args.config)
        if c.network.credentials == "auto":
            raise ValueError(
                f"{args.config}: network.credentials must name the run's "
                "password file (fleetmap credentials makes one)"
            )
        conf = router_config(c.network, [args.listen], Keys(c.run.run_id), c.run.robots)
    if args.write:
        args.write.write_text(str(conf) + "\n")
        print(f"router configuration: {args.write} (zenohd -c {args.write})")
        return 0
    run_router(conf, [args.listen])
    return 0


def _cmd_credentials(args) -> int:
    from fleetmap.transport.network import write_credentials
    from fleetmap.transport.settings import fleet_nodes

    path = write_credentials(args.out, fleet_nodes(_ids(args.robots)))
    print(f"credentials: {path} (give each host the file, or only its own line)")
    return 0


def _cmd_certs(args) -> int:
    from fleetmap.transport.certs import make_certificates
    from fleetmap.transport.network import ROUTER
    from fleetmap.transport.settings import fleet_nodes

    nodes = [ROUTER, *fleet_nodes(_ids(args.robots))]
    folder = make_certificates(args.out, nodes, tuple(_ids(args.hosts)))
    print(
        f"certificates: {folder} (ca.pem for every host; NODE.pem and NODE.key for each "
        "node's own; keep ca.key off the robots)"
    )
    return 0


_COMMANDS = {
    "run": _cmd_run,
    "sweep": _cmd_sweep,
    "replay": _cmd_replay,
    "score": _cmd_score,
    "figure": _cmd_figure,
    "pause": lambda args: _cmd_control(args, True),
    "resume": lambda args: _cmd_control(args, False),
    "data": _cmd_data,
    "export": _cmd_export,
    "bench": _cmd_bench,
    "sim": _cmd_sim,
    "merger": _cmd_merger,
    "agent": _cmd_agent,
    "router": _cmd_router,
    "credentials": _cmd_credentials,
    "certs": _cmd_certs,
}

if __name__ == "__main__":
    sys.exit(main())
