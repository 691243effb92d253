"""What a run's metrics.json holds: each top-level key's type, unit and meaning.

experiments.outputs writes these keys and no others (a test compares a run's file with this
table), and the docs' metrics reference is generated from it.
"""

from __future__ import annotations

PER_ROBOT = "object by robot"

# key: (type, unit, meaning)
METRICS_SCHEMA: dict[str, tuple[str, str, str]] = {
    "schema": ("int", "", "version of this layout (1)"),
    "world": ("string", "", "the world's name, or its map file"),
    "robots": ("list of strings", "", "robot ids in run order"),
    "seed": ("int", "", "run.seed"),
    "sim_time_s": ("float", "s", "sim time when the run ended"),
    "max_sim_time_s": ("float", "s", "sim.max_sim_time_s"),
    "wall_time_s": ("float", "s", "wall time of the whole run, start-up and outputs included"),
    "realtime_factor": ("float", "", "sim_time_s / wall_time_s"),
    "end_reason": (
        "string",
        "",
        "explored, coverage (run.stop_at_coverage reached), max_sim_time or stopped",
    ),
    "coverage": (
        "float",
        "",
        "share of the truth's reachable free area the merged map knows as free, at the end",
    ),
    "time_to_coverage_s": (
        "object by level",
        "s",
        "sim time coverage first reached 0.90, 0.95, 0.99 (null: never)",
    ),
    "map_quality": (
        "object",
        "",
        "scores of the merged map against the truth: coverage, "
        "occ_precision (occupied cells within a cell of a wall), wall_recall (wall "
        "cells within a cell of an occupied one), false_free (share of free cells "
        "on a wall), ...",
    ),
    "bytes_sent": (PER_ROBOT, "B", "payload each agent put on the wire"),
    "bytes_sent_with_overhead": (PER_ROBOT, "B", "bytes_sent plus Zenoh/TCP framing per message"),
    "bytes_received": (PER_ROBOT, "B", "payload the merger sent to each robot"),
    "bytes_per_m2_mapped": (
        "float",
        "B/m²",
        "fleet payload, both directions, per square metre the merged map knows",
    ),
    "messages_sent": (PER_ROBOT, "", "messages each agent put"),
    "messages_received": (PER_ROBOT, "", "messages the merger sent to each robot"),
    "bytes_received_with_overhead": (PER_ROBOT, "B", "bytes_received plus framing"),
    "distance_m": (PER_ROBOT, "m", "path length driven"),
    "distance_total_m": ("float", "m", "sum of distance_m"),
    "idle_time_s": (PER_ROBOT, "s", "time each robot stood still while in the run"),
    "overlap_ratio": ("float", "", "share of mapped cells seen by more than one robot"),
    "goal_flips_deferred": (
        "int",
        "",
        "targets kept from a robot that was moved off them merger.goal_flip_limit times",
    ),
    "set_aside_lifts": (
        "int",
        "",
        "times set-aside targets were offered again because nothing else was left",
    ),
    "idle_with_frontier_s": (
        PER_ROBOT,
        "s",
        "time each robot held no goal while a frontier was reachable for it on its cluster's map",
    ),
    "frontier_cells_at_end": (
        "int",
        "cells",
        "frontier cells left on the merged map at the end (0 for a truly explored map)",
    ),
    "frontier_cells_unreachable_at_end": (
        "int",
        "cells",
        "of those, cells no robot has a path "
        "to (furniture outlines, rooms behind a closed "
        "doorway)",
    ),
    "robots_lost": (
        PER_ROBOT,
        "s",
        "robots whose agent went, with the sim time the merger dropped them",
    ),
    "distance_home_m": (
        PER_ROBOT,
        "m",
        "how far each robot's true pose ended from its start (run.return_home: within the "
        "goal tolerance, unless it could not get there)",
    ),
    "robots_entered": (
        "object by robot: lists",
        "s",
        "robots that entered after the start (run.joins, an agent back after a crash "
        "or after a freeze longer than its lease), with the sim times they entered at",
    ),
    "paused_s": ("float", "s", "sim time exploration was paused (fleetmap pause / resume)"),
    "robots_without_outputs": (
        "list of strings",
        "",
        "robots whose agent ended without writing its figures (an unplanned crash)",
    ),
    "merger_restarts": (
        "list",
        "",
        "merger restarts (run.faults merger@T): when, and the "
        "cells and snapshot bytes each layer was rebuilt from",
    ),
    "strategy": ("string", "", "merger.strategy"),
    "cell_model": ("string", "", "run.cell_model"),
    "encoding": ("string", "", "run.encoding"),
    "compute_s": (
        "object",
        "s",
        "assignment: merger time assigning; cpu: CPU of the sim, the merger and each agent",
    ),
    "trajectory_ate_rmse_m": (
        PER_ROBOT,
        "m",
        "absolute trajectory error (RMSE) of each robot's own pose estimate",
    ),
    "trajectory_errors": (
        PER_ROBOT,
        "m, deg",
        "ATE in the start frame and after the best rigid alignment (ate_aligned_rmse_m), "
        "and relative pose errors over 1 m and 10 m of path (translation and rotation)",
    ),
    "collisions": (PER_ROBOT, "ticks", "ticks each robot's body touched a wall or a robot"),
    "global_frame_in_world": ("[x, y, yaw]", "m, rad", "the merged map's frame in the world"),
    "true_start_poses": (PER_ROBOT, "m, rad", "each robot's start pose in the world"),
    "known_starts": ("bool", "", "run.known_starts (false: the merger aligned the maps)"),
    "alignment": (
        PER_ROBOT,
        "m, deg",
        "each robot's map alignment error at its start pose, and when it merged",
    ),
    "merges_accepted": ("int", "", "merges the gate let through (unknown starts)"),
    "merges_rejected": ("int", "", "matches the gate refused"),
    "merges_wrong": ("int", "", "accepted merges more than 0.5 m or 5 deg off, undone ones too"),
    "merges_undone": ("int", "", "merges taken back because the maps came to disagree"),
    "merges_wrong_kept": ("int", "", "wrong merges still in force at the end"),
    "joint_graph": (
        "object or null",
        "ms",
        "with merger.joint_graph: submap pairs matched, candidates found, optimisations, "
        "matches trusted in the last one, and the CPU per match (median, max); else null",
    ),
    "bad_messages": (
        "object by node",
        "",
        "messages each node counted as bad and dropped, by reason",
    ),
    "ticks": ("int", "", "ticks the sim stepped"),
    "link": (
        "object",
        "B",
        "the link model's settings and per robot and direction the "
        "bytes, messages, losses, busiest second, time out of reach and the end drain",
    ),
    "layers_exact": (
        PER_ROBOT,
        "",
        "whether the merger's layer equals the robot's final grid "
        "bit for bit, and how many cells differ",
    ),
    "staleness_s": (
        PER_ROBOT,
        "s",
        "age of the newest data the merger holds of each robot (median and max over the run)",
    ),
}
