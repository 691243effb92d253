"""Settings of the merger: fusion, frontiers and assignment."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class MergerConfig:
    resolution_m: float = 0.05  # cell side of the global map
    assign_period_s: float = 1.0  # frontiers are assigned this often
    map_period_s: float = 1.0  # monitor stream
    strategy: str = "greedy"  # a name from merger.strategies.available_strategies()
    frontier_min_cells: int = 8  # 0.4 m of frontier at 5 cm
    planning_factor: int = 2  # plan on cells of planning_factor x resolution
    robot_radius_m: float = 0.2  # for planning: a robot body's radius
    inflation_m: float = 0.4  # paths keep a robot's centre this far from obstacles if they can
    unknown_cost: float = 2.0  # cost multiplier of unknown cells (traversable)
    utility_weight_m: float = 12.0  # a fresh frontier is worth this much path [m]
    discount_radius_m: float = 4.0  # utility discounted near assigned targets (Burgard)
    hysteresis_m: float = 2.0  # bonus of a robot's current target
    gain_radius_m: float = 4.0  # sensor disc of the "gain" strategy's information gain
    passage_width_m: float = 1.2  # "rooms": openings up to this wide (doors) separate rooms
    # A frontier no path reaches (the short face of a desk, within a robot's radius of its
    # corners; a pocket past a gap narrower than a robot) is offered to a robot with no other
    # frontier left, at the cheapest place it can reach that sees the frontier within this
    # distance; 0: never. Within 1 m the robot looks at faces from beside them; far wider
    # (4 m) it walks to pockets all over a building and runs end explored far later.
    view_radius_m: float = 1.0
    set_aside_radius_m: float = 0.7  # frontiers this near a failed or reached goal: set aside
    goal_flip_limit: int = 3  # moved off a target this often: not sent back till its goal ends
    min_explore_time_s: float = 3.0  # a run is not "explored" before this sim time
    # Map alignment (unknown starts): attempts, gate and consistency.
    align_period_s: float = 5.0
    align_min_occupied: int = 1000  # occupied cells each map needs before an attempt
    align_min_score: float = 0.35  # mean field value of the source's points (0..1)
    # A search that finds no pose scoring align_min_score is run again on cells this many map
    # cells wide (8: 0.4 m), bounded at align_coarse_min_score: a map of which only half
    # overlaps the other's scores about half over all its points (0.23-0.28 on the acapulco
    # log's thirds at their true poses), too low to find at the fine level within the budget.
    # Its pose must then score align_min_score over the points that land on the target's
    # known cells, and pass every other gate. 0: no second search.
    align_coarse_factor: int = 8
    align_coarse_min_score: float = 0.25  # the second search's bound (see align_coarse_factor)
    # When the second search finds no pose clear of its rivals, a third runs at the fine level,
    # with a source point on the target's open floor (cells seen free twice, beside no wall)
    # scoring -align_free_penalty instead of 0, bounded at align_open_floor_min_score: in a
    # building of look-alike parts a pose that overlaps more of the other map fits more walls,
    # but also draws walls across its floor, which the true pose of a small overlap does not
    # (the orebro log's thirds, corrected poses: a rival 17 m off at 90 deg scored above the
    # truth on both coarser searches). Its pose must pass the same gates as the second's. 0:
    # no third search.
    align_free_penalty: float = 1.0
    align_open_floor_min_score: float = 0.2  # the third search's bound
    # After a third search that passed nothing, the pair's next waits until its two maps hold
    # this many times as many occupied cells: it costs seconds to a minute on large maps, and
    # on maps that barely changed it finds what it found (a replay of the infinite-corridor
    # log, where no pair passes it, ran it on every attempt). Not more: the orebro replay's
    # r1 fails it on its first maps, and they never grow 1.5 times after.
    align_open_floor_growth: float = 1.2
    align_min_margin: float = 0.03  # over the best hypothesis outside 1 m and 10 deg
    align_min_overlap_cells: int = 4000  # 10 m^2 at 5 cm
    align_max_occupied_conflict: float = 0.3  # source occupied far inside target free space
    align_max_free_conflict: float = 0.05  # source free far inside target obstacles
    align_conflict_free_at: int = -26  # log-odds units: target free seen free twice
    # A rival of the overlap-normalised margin test (a map one room along) is ruled out when,
    # refined, its walls fall on the target's firm free floor this many times as often as T's
    # (or as 0.5 %, if more): two maps of a whole building of identical rooms fit one room
    # along as well as at the truth, but there the corridor's end walls cross open floor.
    align_rival_conflict_ratio: float = 3.0
    # estimates in a row that must agree before a merge is committed
    align_consistent_needed: int = 3
    align_consistent_m: float = 0.2  # how near two estimates must be to agree
    align_consistent_rad: float = 0.035  # 2 deg; also how far refinements may move a merge
    # Point lookups per search of an attempt (deterministic): the third search on the orebro
    # log's thirds runs out of 3e9.
    align_budget: int = 10_000_000_000
    # each merge is refined and tested again this often (undone if it fails)
    refine_period_s: float = 10.0
    refine_max_change_m: float = 0.3  # a refinement that moves a merge more than this is not taken
    refine_max_change_rad: float = 0.05  # the same in heading
    # Merge hypotheses are held against the robots' sightings of each other (merger.sightings)
    # where a clear line of sight is at most this long [m]; 0: not at all.
    sighting_range_m: float = 6.0
    # Ticks a hypothesis put a robot in a teammate's clear view unseen (and more than twice
    # as many as seen) that refuse it, or undo its merge.
    sighting_refutations: int = 3
    end_after_rounds: int = 3  # rounds in a row without a reachable frontier
    # Robots that send submaps (agent.send_submaps) and share a cluster: match their submaps
    # to each other's and place each submap where one pose graph over all of them puts it
    # (merger.joint_graph), every refine_period_s.
    joint_graph: bool = False

    def __post_init__(self) -> None:
        from fleetmap.merger.strategies import available_strategies, is_known_strategy

        if not is_known_strategy(self.strategy):
            known = ", ".join(sorted(available_strategies()))
            raise ValueError(f"merger.strategy must be one of {known}, got {self.strategy!r}")
        for name in (
            "resolution_m",
            "assign_period_s",
            "map_period_s",
            "inflation_m",
            "discount_radius_m",
            "set_aside_radius_m",
            "gain_radius_m",
            "passage_width_m",
        ):
            if not getattr(self, name) > 0:
                raise ValueError(f"merger.{name} must be positive, got {getattr(self, name)!r}")
        if not self.sighting_range_m >= 0:
            raise ValueError(f"merger.sighting_range_m must be >= 0, got {self.sighting_range_m!r}")
        if self.sighting_refutations < 1:
            raise ValueError(
                f"merger.sighting_refutations must be >= 1, got {self.sighting_refutations}"
            )
        if self.align_coarse_factor < 0 or not 0 < self.align_coarse_min_score <= 1:
            raise ValueError(
                "merger.align_coarse_factor must be >= 0 and align_coarse_min_score in (0, 1], "
                f"got {self.align_coarse_factor!r}, {self.align_coarse_min_score!r}"
            )
        if not self.align_open_floor_growth >= 1:
            raise ValueError(
                f"merger.align_open_floor_growth must be >= 1, got {self.align_open_floor_growth!r}"
            )
        if not self.align_free_penalty >= 0 or not 0 < self.align_open_floor_min_score <= 1:
            raise ValueError(
                "merger.align_free_penalty must be >= 0 and align_open_floor_min_score in "
                f"(0, 1], got {self.align_free_penalty!r}, {self.align_open_floor_min_score!r}"
            )
        if not self.align_rival_conflict_ratio > 1:
            raise ValueError(
                "merger.align_rival_conflict_ratio must be > 1, got "
                f"{self.align_rival_conflict_ratio!r}"
            )
        if not self.view_radius_m >= 0:
            raise ValueError(f"merger.view_radius_m must be >= 0, got {self.view_radius_m!r}")
        if (
            min(
                self.frontier_min_cells,
                self.planning_factor,
                self.end_after_rounds,
                self.goal_flip_limit,
            )
            < 1
        ):
            raise ValueError(
                "merger.frontier_min_cells, planning_factor, end_after_rounds, "
                "goal_flip_limit must be >= 1"
            )

    def map_every_ticks(self, tick_s: float) -> int:
        """The merger publishes its map update on the ticks that are multiples of this."""
        return max(1, round(self.map_period_s / tick_s))
