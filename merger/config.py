"""Settings of the merger: fusion, frontiers and assignment."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class MergerConfig:
    resolution_m: float = 0.05
    assign_period_s: float = 1.0
    map_period_s: float = 1.0  # monitor stream
    strategy: str = "greedy"
    frontier_min_cells: int = 8  # 0.4 m of frontier at 5 cm
    planning_factor: int = 2
    robot_radius_m: float = 0.2
    inflation_m: float = 0.4
    unknown_cost: float = 2.0
    utility_weight_m: float = 12.0  # a fresh frontier is worth this much path [m]
    discount_radius_m: float = 4.0  # utility discounted near assigned targets (Burgard)
    hysteresis_m: float = 2.0  # bonus of a robot's current target
    failed_radius_m: float = 0.7  # frontiers this near a failed goal are set aside for it
    min_explore_time_s: float = 3.0
    end_after_rounds: int = 3  # rounds in a row without a reachable frontier

    def __post_init__(self) -> None:
        if self.strategy not in ("greedy",):
            raise ValueError(f"merger.strategy must be one of ('greedy',), got {self.strategy!r}")
        for name in ("resolution_m", "assign_period_s", "map_period_s", "inflation_m",
                     "discount_radius_m", "failed_radius_m"):
            if not getattr(self, name) > 0:
                raise ValueError(f"merger.{name} must be positive, got {getattr(self, name)!r}")
        if self.frontier_min_cells < 1 or self.planning_factor < 1 or self.end_after_rounds < 1:
            raise ValueError("merger.frontier_min_cells, planning_factor, end_after_rounds >= 1")
