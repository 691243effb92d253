"""The sim core: true poses of every robot, their lidar scans and odometry, and their motion.
No I/O: the sim node wraps it in a Zenoh session."""

from __future__ import annotations

import numpy as np

from fleetmap.gridmap.transform import Pose2, compose, invert
from fleetmap.sim.config import SimConfig
from fleetmap.sim.motion import DriveLimits, check_starts, clamp_command
from fleetmap.sim.odometry import Odometry
from fleetmap.sim.scene import Scene
from fleetmap.sim.worlds import World


class Simulation:
    """Owns the scene, the robots' true poses and the ground truth of the run.

    Parameters
    ----------
    world : the world (truth raster in the world frame).
    starts : true start pose of each robot in the world frame.
    config : sim settings.
    seed : run seed; the lidar noise stream derives from it.
    absent : robots (by index) whose bodies are not in the world until they enter (enter()):
        late joiners. Until then they stand at their starts in no one's way and unseen.
    """

    def __init__(
        self,
        world: World,
        starts: list[Pose2],
        config: SimConfig,
        seed: int,
        absent: frozenset[int] = frozenset(),
    ):
        self.config = config
        self.world = world
        self.starts = [tuple(map(float, s)) for s in starts]
        self.poses: list[Pose2] = list(self.starts)
        self.present = [k not in absent for k in range(len(self.starts))]
        self.checker = check_starts(world.truth, self.starts, config.robot_radius_m)
        self.scene = Scene(
            world.truth, len(starts), config.robot_radius_m, config.robot_shape, config.ray_threads
        )
        self.scene.place(self.poses, self.present)
        self.rng = np.random.default_rng([seed, 0x5CA7])
        amin, inc = config.beam_angles()
        self.angle_min, self.angle_inc = amin, inc
        self.angles = amin + inc * np.arange(config.lidar_beams)
        self.collisions = [0] * len(starts)
        alphas = (0.0, 0.0, 0.0, 0.0) if config.perfect_odometry else config.odometry_alphas
        self.odometers = [
            Odometry(alphas, np.random.default_rng([seed, k, 0x0D0])) for k in range(len(starts))
        ]
        self.trajectory: list[list[Pose2]] = [[p] for p in self.poses]

    def scans(self) -> np.ndarray:
        """Noisy ranges [m] of every robot, (R, N) float32; max range means no return."""
        c = self.config
        true = self.scene.cast(self.poses, self.angles, c.lidar_max_range_m, c.see_robots)
        return noisy_ranges(true, c.lidar_max_range_m, c.lidar_noise_m, self.rng)

    def odometry(self, k: int) -> Pose2:
        """Robot k's odometry pose in its start frame (exact with perfect_odometry)."""
        return self.odometers[k].pose

    def true_local_pose(self, k: int) -> Pose2:
        """Robot k's true pose in its start frame (ground truth for trajectory errors)."""
        return compose(invert(self.starts[k]), self.poses[k])

    def move(self, commands: list[tuple[float, float]]) -> None:
        """Apply one tick of velocity commands in robot order, each a checked swept disc."""
        limits = DriveLimits(self.config.v_max_mps, self.config.w_max_radps)
        for k, (v, w) in enumerate(commands):
            if not self.present[k]:
                self.trajectory[k].append(self.poses[k])
                continue
            v, w = clamp_command(v, w, limits)
            others = [(p[0], p[1]) for m, p in enumerate(self.poses) if m != k and self.present[m]]
            pose, collided = self.checker.move(self.poses[k], v, w, self.config.tick_s, others)
            self.odometers[k].update(self.poses[k], pose)
            self.poses[k] = pose
            self.collisions[k] += int(collided)
            self.trajectory[k].append(pose)
        self.scene.place(self.poses, self.present)

    def enter(self, k: int) -> None:
        """Robot k's body appears at its pose (a late joiner at its start)."""
        self.present[k] = True
        self.scene.place(self.poses, self.present)

    def close(self) -> None:
        self.scene.close()


def noisy_ranges(
    true_m: np.ndarray, max_range_m: float, noise_m: float, rng: np.random.Generator
) -> np.ndarray:
    """True ranges [m] with Gaussian noise on the returns (kept short of max_range_m, which
    means no return), as float32."""
    hit = true_m < max_range_m
    noisy = true_m + rng.normal(0.0, noise_m, true_m.shape) * hit
    noisy = np.where(hit, np.clip(noisy, 0.0, np.nextafter(max_range_m, 0)), true_m)
    return noisy.astype(np.float32)
