"""Settings of an agent: mapping, publishing and navigation."""

from __future__ import annotations

from dataclasses import dataclass

MATCHERS = ("auto", "map", "recent_scans")
# A log whose scans are further apart than this along the odometry [m], at the median, is
# matched against its recent scans: odometry over such steps is off by more than the map
# matcher's window (the real logs: 5 cm and 1.5 deg at the median over 0.7 m, 13 cm and 8 deg
# at the 90th percentile), and its fit from the prediction then fails for most scans.
SPARSE_STEP_M = 0.15


@dataclass(frozen=True)
class AgentConfig:
    resolution_m: float = 0.05  # cell side of the robot's grid
    publish_period_s: float = 1.0  # a map delta every this long
    max_delta_cells: int = 40_000  # cap per delta; the rest goes in the next one
    ack_timeout_s: float = 3.0  # unacknowledged cells are marked dirty again after this
    robot_radius_m: float = 0.2  # for planning: the body's radius
    inflation_m: float = 0.4  # paths keep the robot centre this far from obstacles if they can
    planning_factor: int = 2  # plan on cells of planning_factor x resolution
    unknown_cost: float = 2.0  # cost multiplier of unknown cells (traversable)
    replan_period_s: float = 1.0  # the path to the goal is planned again this often
    lookahead_m: float = 0.35  # pure pursuit follows the path point this far ahead
    goal_tolerance_m: float = 0.3  # a goal is reached within this distance
    v_max_mps: float = 0.5  # largest commanded forward speed
    w_max_radps: float = 1.5  # largest commanded turn rate
    blocked_after_s: float = 3.0  # no progress for this long while driving: blocked
    max_replans_blocked: int = 3  # then the goal is reported unreachable
    # Driving, but the planned path to the goal not 0.5 m shorter than its shortest yet for this
    # long: unreachable (a robot going back and forth between two routes on its own map).
    stall_after_s: float = 40.0
    # No path to the goal: the way may be held by a teammate that waits for this robot in turn
    # (robots map each other as obstacles). Back away this far from what the own map shows, wait
    # yield_wait_s x (1 + the robot's rank in the run), so two such robots do not come back
    # together, and plan again, up to max_yields times per goal; then the goal is unreachable.
    yield_m: float = 1.0
    yield_wait_s: float = 2.0  # see yield_m
    max_yields: int = 1  # see yield_m
    scan_matching: bool = True  # correct odometry by matching each scan to the own map
    # What a scan is matched against: "map", the own map in a small window (0.15 m, 4 deg;
    # for scans at a sensor's rate, centimetres apart), "recent_scans", the last 10 scans in a
    # wide one (0.4 m, 12 deg; for thinned scans, as the real logs' 0.2-1 m apart), or "auto":
    # "map" in sim runs, and in a replay by its log's median step between scans
    # (matcher_for_step).
    matcher: str = "auto"
    match_window_m: float = 0.15  # search half-width around the odometry prediction
    match_window_deg: float = 4.0  # search half-width in heading
    # The map matcher's one wider search when nothing fits in the window (odometry off by
    # more in one scan: a slip, or a rare draw of the noise while turning fast).
    match_recovery_window_m: float = 0.3  # its half-width around the prediction
    match_recovery_window_deg: float = 20.0  # its half-width in heading; 0: no wider search
    match_translation_weight: float = 20.0  # pull towards the odometry prediction [1/m]
    match_rotation_weight: float = 0.0  # [1/rad]
    # The map matcher's pose estimate (scan matching and loop closure) leaves out each run of
    # returns at most this wide [m] that stands in front of the beams on both sides: a
    # teammate's body (2 x robot_radius_m) or another thing that moves. A robot beside a
    # teammate otherwise matches the teammate's body, which keeps its place relative to it
    # while both drive, and its estimate stands still or slides with it. The map keeps every
    # return (it shows the teammates to plan around). 0: every return is matched.
    moving_width_m: float = 0.5
    # Close loops in the own map (agents.loop_closure): a pose graph over the scans (each 0.2 m
    # or 2 deg from the last), optimised when a scan matches an old submap; the map is then
    # placed again from its submaps at the corrected poses. It corrects the scan matcher's
    # poses, so without scan_matching (exact odometry) it does nothing.
    loop_closure: bool = True
    submap_nodes: int = 50  # pose graph nodes (0.2 m or 2 deg apart) per submap of the map
    # With loop closure: raw odometry between nodes as edges beside the matched steps, whose
    # translation is then trusted to 0.2 m instead of 0.05 m (a matcher slides along corridors,
    # odometry drifts in heading). Always on with the recent-scans matcher.
    loop_odometry_edges: bool = False
    # With loop closure and a delta encoding (sparse, sparse-z, patch): send the submaps and
    # their poses instead of the map, so a loop closure costs the poses that moved, not the
    # cells. Off by default: submaps overlap, and each carries its own copy of what they share,
    # so between loop closures they cost more bytes than the map (experiments/results/
    # submaps_on_wire/). The full encodings republish the whole map every period
    # (nav_msgs/OccupancyGrid's way) and always send the map itself.
    send_submaps: bool = False
    record_deltas: bool = False  # write every delta payload to OUT/deltas/ (benchmarks)
    # Quantization of transmitted values, in cell-value units (1/32 log-odds): 1 is exact (int8
    # holds the clamps); k > 1 sends round(value / k), the merger holds that times k (within
    # k/2 of the robot's value), and a cell whose sent value would not change is not resent.
    value_step: int = 1

    @property
    def closes_loops(self) -> bool:
        """Whether the robot closes loops: loop_closure over scan matching."""
        return self.loop_closure and self.scan_matching

    def sends_submaps(self, cells: str) -> bool:
        """Whether the robot sends submaps for an encoding's cells (send_submaps)."""
        return self.send_submaps and self.closes_loops and cells in ("changed", "changed_box")

    @property
    def scan_matcher(self) -> str:
        """The matcher in use: "auto" is "map", for a sim's scans at the sensor's rate (a replay
        names one for its log before it starts: matcher_for_step)."""
        return matcher_for_step(self.matcher, 0.0)

    def check_sent_as(self, cells: str) -> None:
        """Refuse closing loops when the map goes out as scans (an encoding's cells "scans"):
        each is sent once, at the pose it had then, and a loop closure moves those poses."""
        if cells == "scans" and self.closes_loops:
            raise ValueError(
                "run.encoding scan sends each scan once, at the pose it had then, "
                "and a loop closure moves those poses: set agent.loop_closure = "
                "false (or agent.scan_matching = false)"
            )

    def __post_init__(self) -> None:
        positive = (
            "resolution_m",
            "publish_period_s",
            "ack_timeout_s",
            "robot_radius_m",
            "inflation_m",
            "replan_period_s",
            "lookahead_m",
            "goal_tolerance_m",
            "v_max_mps",
            "w_max_radps",
            "blocked_after_s",
            "yield_m",
            "yield_wait_s",
            "stall_after_s",
        )
        for name in positive:
            if not getattr(self, name) > 0:
                raise ValueError(f"agent.{name} must be positive, got {getattr(self, name)!r}")
        if not 1 <= self.value_step <= 64:
            raise ValueError(f"agent.value_step must be in 1..64, got {self.value_step}")
        if not (self.match_translation_weight >= 0 and self.match_rotation_weight >= 0):
            raise ValueError(
                "agent.match_translation_weight and match_rotation_weight must be "
                f">= 0, got {self.match_translation_weight!r}, "
                f"{self.match_rotation_weight!r}"
            )
        if not (0 <= self.match_recovery_window_deg < 180 and self.match_recovery_window_m >= 0):
            raise ValueError(
                "agent.match_recovery_window_deg must be in [0, 180) and "
                "match_recovery_window_m >= 0, got "
                f"{self.match_recovery_window_deg!r}, {self.match_recovery_window_m!r}"
            )
        if not self.moving_width_m >= 0:
            raise ValueError(f"agent.moving_width_m must be >= 0, got {self.moving_width_m!r}")
        if self.matcher not in MATCHERS:
            raise ValueError(
                f"agent.matcher must be one of {', '.join(MATCHERS)}, got {self.matcher!r}"
            )
        if self.loop_odometry_edges and not self.closes_loops:
            raise ValueError(
                "agent.loop_odometry_edges needs agent.loop_closure and agent.scan_matching"
            )
        if self.max_yields < 0:
            raise ValueError(f"agent.max_yields must be >= 0, got {self.max_yields}")
        if self.max_delta_cells < 1 or self.planning_factor < 1 or self.unknown_cost < 1:
            raise ValueError("agent.max_delta_cells, planning_factor and unknown_cost must be >= 1")
        if self.submap_nodes < 1:
            raise ValueError(f"agent.submap_nodes must be >= 1, got {self.submap_nodes}")


def matcher_for_step(matcher: str, median_step_m: float) -> str:
    """The matcher agent.matcher names for scans median_step_m apart: itself, or for "auto"
    "recent_scans" past SPARSE_STEP_M and "map" within it."""
    if matcher != "auto":
        return matcher
    return "recent_scans" if median_step_m > SPARSE_STEP_M else "map"
