"""Settings of the sim: world, robot bodies, lidar, clock."""

from __future__ import annotations

import math
from dataclasses import dataclass

MIN_TICK_S = 1e-3
MAX_TICKS = 10_000_000  # a run of 11.6 days at the default 0.1 s tick
MAX_WORLD_SIDE_M = 1000.0  # built-in worlds; map files are bounded by gridmap.mapio


@dataclass(frozen=True)
class SimConfig:
    world: str = "office"  # built-in name or a map YAML path
    world_size_m: tuple[float, float] = (30.0, 20.0)  # built-in worlds only
    resolution_m: float = 0.05  # truth raster
    tick_s: float = 0.1  # the lock step's period: every node handles one tick per step
    robot_radius_m: float = 0.2  # the robot body's radius
    robot_shape: str = "sphere"  # "cylinder" or "sphere": same disc in the scan plane
    v_max_mps: float = 0.5  # the body's largest forward speed
    w_max_radps: float = 1.5  # the body's largest turn rate
    lidar_beams: int = 360  # rays per scan
    lidar_fov_rad: float = 2 * math.pi  # field of view of a scan, centred ahead
    lidar_max_range_m: float = 10.0  # rays end here; longer ones clear free space up to it
    lidar_noise_m: float = 0.01  # standard deviation of the Gaussian range noise
    lidar_rate_hz: float = 10.0  # scans per second
    # rayTestBatch threads (0: all cores). Any value gives the same ranges; 2 casts a 4-robot
    # scan 1.5x faster while the rest of the lock step waits for it, at ~10 % more CPU.
    ray_threads: int = 2
    see_robots: bool = True  # lidars see the other robots' bodies
    # Pace the ticks to the wall clock (a demo, e.g. with --rerun spawn): the same results,
    # never faster than real time.
    realtime: bool = False
    # alpha1..4 of the odometry motion model (Thrun et al.): rotation from rotation, rotation from
    # translation, translation from translation, translation from rotation
    odometry_alphas: tuple[float, float, float, float] = (0.05, 0.01, 0.05, 0.01)
    # Odometry drifts by the motion model above (agent.scan_matching corrects it); true:
    # exact odometry (then set agent.scan_matching = false: nothing to correct).
    perfect_odometry: bool = False
    max_sim_time_s: float = 1800.0  # the run ends here if nothing ended it before
    log: str = ""  # a CARMEN log to replay instead of simulating (fleetmap replay)
    log_poses: str = "corrected"  # "corrected" or "odometry" local poses in replay
    log_max_range_m: float = 30.0  # mapping cap of log beams; longer returns: free only
    log_no_return_m: float = 0.0  # how far a no-return beam clears [m]; 0: dropped
    log_drain_s: float = 60.0  # after the log: last scans again, so the merger can finish
    # (a merge needs 3 consistent attempts 5 s apart, and clusters join one pair at a time)

    def __post_init__(self) -> None:
        checks = {"tick_s": MIN_TICK_S <= self.tick_s <= 10.0,
                  "resolution_m": 0.005 <= self.resolution_m <= 1.0,
                  "world_size_m": all(0 < v <= MAX_WORLD_SIDE_M for v in self.world_size_m),
                  "robot_radius_m": self.robot_radius_m > 0,
                  "lidar_beams": self.lidar_beams >= 1,
                  "lidar_max_range_m": self.lidar_max_range_m > 0,
                  "lidar_noise_m": self.lidar_noise_m >= 0,
                  "lidar_rate_hz": self.lidar_rate_hz > 0, "ray_threads": self.ray_threads >= 0,
                  "v_max_mps": self.v_max_mps > 0,
                  "w_max_radps": self.w_max_radps > 0, "max_sim_time_s": self.max_sim_time_s > 0,
                  "lidar_fov_rad": 0 < self.lidar_fov_rad <= 2 * math.pi + 1e-9,
                  "log_no_return_m": 0 <= self.log_no_return_m <= self.log_max_range_m}
        for name, ok in checks.items():
            if not ok:
                raise ValueError(f"sim.{name} is out of range: {getattr(self, name)!r}")
        ticks = self.max_sim_time_s / self.tick_s
        if ticks > MAX_TICKS:
            raise ValueError(f"sim.max_sim_time_s / sim.tick_s is {ticks:.3g} ticks, more than "
                             f"{MAX_TICKS:,}")
        if self.robot_shape not in ("cylinder", "sphere"):
            raise ValueError("sim.robot_shape must be cylinder or sphere, got "
                             f"{self.robot_shape!r}")

    @property
    def scan_every_ticks(self) -> int:
        return max(1, round(1.0 / (self.lidar_rate_hz * self.tick_s)))

    def beam_angles(self) -> tuple[float, float]:
        """(angle_min, increment) [rad]; a full circle does not repeat its first beam."""
        full = abs(self.lidar_fov_rad - 2 * math.pi) < 1e-9
        n = self.lidar_beams
        inc = self.lidar_fov_rad / (n if full or n == 1 else n - 1)
        return -self.lidar_fov_rad / 2, inc
