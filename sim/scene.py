"""The PyBullet scene: walls from the merged rectangles of the truth raster, robots as kinematic
bodies, and the lidar of every robot cast in one rayTestBatch per scan.

Ray cost grows with the number of bodies (about 13 ns per body per ray here) while one concave
triangle mesh costs about 11 us per ray whatever its size. So a plan with few rectangles (built-in
worlds: ~50) gets one static box per rectangle (5x faster than the mesh on the office, and 1.6x
faster than compounds of 16 boxes); a noisy real plan (the Willow crop: 3239 rectangles) gets one
static mesh of the rectangles' side faces (3x faster than boxes there)."""

from __future__ import annotations

import math

import numpy as np
import pybullet as pb

from fleetmap.gridmap.raycast import first_occupied_m
from fleetmap.gridmap.scoring import TruthRaster

WALL_HEIGHT_M = 1.0
LIDAR_HEIGHT_M = 0.3
ROBOT_HEIGHT_M = 0.5
PARKED_XY_M = (1000.0, 1000.0)  # where bodies wait before they are placed (10 m apart)
MAX_RAYS_PER_BATCH = 16000  # pybullet refuses batches of 16384 rays or more
GROUP_WALLS, GROUP_ROBOTS = 1, 2
MAX_BOX_BODIES = 600  # above this many rectangles the walls become one triangle mesh
# A ray is cast this far past where it enters a wall cell of the truth raster.
RAY_MARGIN_M = 0.05


def merge_rectangles(occupied: np.ndarray) -> list[tuple[int, int, int, int]]:
    """Cover the True cells by disjoint rectangles (row0, col0, row1, col1), end exclusive:
    runs along each row, extended downwards while the next row has the same run."""
    open_rects: dict[tuple[int, int], int] = {}  # (col0, col1) -> row0
    out = []
    h, _ = occupied.shape
    for r in range(h + 1):
        runs = set()
        if r < h:
            row = np.concatenate([[False], occupied[r], [False]]).astype(np.int8)
            d = np.diff(row)
            runs = set(
                zip(np.flatnonzero(d == 1).tolist(), np.flatnonzero(d == -1).tolist(), strict=True)
            )
        for key in list(open_rects):
            if key not in runs:
                out.append((open_rects.pop(key), key[0], r, key[1]))
        for key in runs:
            open_rects.setdefault(key, r)
    return out


class Scene:
    """A PyBullet DIRECT world holding the walls and the robots' bodies."""

    def __init__(
        self,
        truth: TruthRaster,
        n_robots: int,
        robot_radius_m: float,
        robot_shape: str = "cylinder",
        ray_threads: int = 1,
    ):
        self.client = pb.connect(pb.DIRECT)
        self.ray_threads = ray_threads  # rayTestBatch threads (0: all cores); same ranges
        self.robot_radius_m = robot_radius_m
        self.truth = truth
        rects = merge_rectangles(truth.occupied)
        self.n_rectangles = len(rects)
        if len(rects) <= MAX_BOX_BODIES:
            self.walls = [self._static_box(truth, r) for r in rects]
        else:
            self.walls = [self._static_mesh(truth, rects)]
        for body in self.walls:
            pb.setCollisionFilterGroupMask(body, -1, GROUP_WALLS, 0xFF, physicsClientId=self.client)
        # Cylinder by default; Bullet ray-tests cylinders by GJK, 4x slower here than a sphere
        # whose section in the scan plane is the same disc (robot_shape="sphere").
        if robot_shape == "cylinder":
            cyl = pb.createCollisionShape(
                pb.GEOM_CYLINDER,
                radius=robot_radius_m,
                height=ROBOT_HEIGHT_M,
                physicsClientId=self.client,
            )
        elif robot_shape == "sphere":
            cyl = pb.createCollisionShape(
                pb.GEOM_SPHERE,
                radius=robot_radius_m,
                collisionFramePosition=[0, 0, LIDAR_HEIGHT_M - ROBOT_HEIGHT_M / 2],
                physicsClientId=self.client,
            )
        else:
            raise ValueError(f"robot_shape must be cylinder or sphere, got {robot_shape!r}")
        self.robots = []
        for k in range(n_robots):
            body = pb.createMultiBody(
                baseMass=0,
                baseCollisionShapeIndex=cyl,
                basePosition=[PARKED_XY_M[0] + 10 * k, PARKED_XY_M[1], ROBOT_HEIGHT_M / 2],
                physicsClientId=self.client,
            )
            pb.setCollisionFilterGroupMask(
                body, -1, GROUP_ROBOTS, 0xFF, physicsClientId=self.client
            )
            self.robots.append(body)

    def _static_box(self, truth: TruthRaster, rect: tuple[int, int, int, int]) -> int:
        r0, c0, r1, c1 = rect
        res = truth.resolution_m
        half = [(c1 - c0) * res / 2, (r1 - r0) * res / 2, WALL_HEIGHT_M / 2]
        centre = [
            ((c0 + c1) / 2 + truth.i0) * res,
            ((r0 + r1) / 2 + truth.j0) * res,
            WALL_HEIGHT_M / 2,
        ]
        shape = pb.createCollisionShape(pb.GEOM_BOX, halfExtents=half, physicsClientId=self.client)
        return pb.createMultiBody(
            baseMass=0,
            baseCollisionShapeIndex=shape,
            basePosition=centre,
            physicsClientId=self.client,
        )

    def _static_mesh(self, truth: TruthRaster, rects: list[tuple[int, int, int, int]]) -> int:
        """One concave mesh of the vertical side faces of every rectangle."""
        res = truth.resolution_m
        verts: list[tuple[float, float, float]] = []
        tris: list[int] = []
        for r0, c0, r1, c1 in rects:
            x0, x1 = (c0 + truth.i0) * res, (c1 + truth.i0) * res
            y0, y1 = (r0 + truth.j0) * res, (r1 + truth.j0) * res
            base = len(verts)
            for x, y in ((x0, y0), (x1, y0), (x1, y1), (x0, y1)):
                verts += [(x, y, 0.0), (x, y, WALL_HEIGHT_M)]
            for k in range(4):
                a, b = base + 2 * k, base + 2 * ((k + 1) % 4)
                tris += [a, b, b + 1, a, b + 1, a + 1]
        shape = pb.createCollisionShape(
            pb.GEOM_MESH,
            vertices=verts,
            indices=tris,
            flags=pb.GEOM_FORCE_CONCAVE_TRIMESH,
            physicsClientId=self.client,
        )
        if shape < 0:
            raise RuntimeError("pybullet could not build the wall mesh")
        return pb.createMultiBody(
            baseMass=0, baseCollisionShapeIndex=shape, physicsClientId=self.client
        )

    def place(
        self, poses: list[tuple[float, float, float]], present: list[bool] | None = None
    ) -> None:
        """Move every robot body to its true pose (kinematic); a body not present (a robot
        yet to join) waits far outside the world, where no ray reaches it."""
        for k, (body, (x, y, yaw)) in enumerate(zip(self.robots, poses, strict=True)):
            if present is not None and not present[k]:
                x, y = PARKED_XY_M[0] + 10 * k, PARKED_XY_M[1]
            pb.resetBasePositionAndOrientation(
                body,
                [x, y, ROBOT_HEIGHT_M / 2],
                pb.getQuaternionFromEuler([0, 0, yaw]),
                physicsClientId=self.client,
            )

    def cast(
        self,
        poses: list[tuple[float, float, float]],
        angles_rad: np.ndarray,
        max_range_m: float,
        see_robots: bool = True,
    ) -> np.ndarray:
        """True ranges [m] of every robot's beams, (R, N) float64; max_range_m where no hit.

        Rays start just outside the robot's own body, so it never sees itself. Each ray is cast
        only a little past where the truth raster says it enters a wall (the walls are that
        raster's rectangles): a ray's cost grows with its length, and most beams end at a wall
        well short of max range. Walls give nearly the same ranges either way (to 0.3 mm at
        most, and about 1 range in 120,000 differs in float32, the scan's type); Bullet's ray
        test of a robot's sphere is exact only to about 1 mm, depending on the ray's length,
        so rays that hit a robot are cast again at full length, as are rays that hit nothing
        that far. The ranges depend only on the poses, so runs repeat to the bit.
        """
        start_r = self.robot_radius_m + 0.005
        centre, direction = self._rays(poses, angles_rad)
        t = self.truth
        reach = np.concatenate(
            [
                np.minimum(
                    first_occupied_m(
                        t.occupied, t.i0, t.j0, t.resolution_m, x, y, yaw + angles_rad, max_range_m
                    )
                    + RAY_MARGIN_M,
                    max_range_m,
                )
                for x, y, yaw in poses
            ]
        )
        fractions, bodies = self._fractions(centre, direction, start_r, reach, see_robots)
        again = ((fractions >= 1.0) & (reach < max_range_m)) | np.isin(bodies, self.robots)
        if again.any():
            reach[again] = max_range_m
            fractions[again] = self._fractions(
                centre[again], direction[again], start_r, reach[again], see_robots
            )[0]
        ranges = start_r + fractions * (reach - start_r)
        return ranges.reshape(len(poses), angles_rad.size)

    @staticmethod
    def _rays(
        poses: list[tuple[float, float, float]], angles_rad: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """Every robot's beams, robot by robot: (R*N, 2) centres [m] and unit directions."""
        pose = np.asarray(poses, dtype=np.float64).reshape(-1, 3)
        centre = np.repeat(pose[:, :2], angles_rad.size, axis=0)
        beam = (pose[:, 2:3] + angles_rad[None, :]).ravel()
        direction = np.stack([np.cos(beam), np.sin(beam)], axis=1)
        return centre, direction

    def _fractions(
        self,
        centre: np.ndarray,
        direction: np.ndarray,
        start_r: float,
        reach_m: np.ndarray,
        see_robots: bool,
    ) -> tuple[np.ndarray, np.ndarray]:
        """rayTestBatch hit fractions (1.0: no hit) and the bodies hit (-1: none) of the rays
        from start_r to reach_m along each direction from its centre."""
        z = np.full((len(centre), 1), LIDAR_HEIGHT_M)
        frm = np.hstack([centre + start_r * direction, z])
        to = np.hstack([centre + reach_m[:, None] * direction, z])
        mask = 0xFF if see_robots else GROUP_WALLS
        fractions = np.empty(len(frm))
        bodies = np.empty(len(frm), dtype=np.int64)
        for k in range(0, len(frm), MAX_RAYS_PER_BATCH):
            hits = pb.rayTestBatch(
                frm[k : k + MAX_RAYS_PER_BATCH],
                to[k : k + MAX_RAYS_PER_BATCH],
                numThreads=self.ray_threads,
                collisionFilterMask=mask,
                physicsClientId=self.client,
            )
            fractions[k : k + len(hits)] = [h[2] if h[0] >= 0 else 1.0 for h in hits]
            bodies[k : k + len(hits)] = [h[0] for h in hits]
        return fractions, bodies

    def close(self) -> None:
        if pb.isConnected(self.client):
            pb.disconnect(self.client)


def raster_ranges(
    truth: TruthRaster,
    pose: tuple[float, float, float],
    angles_rad: np.ndarray,
    max_range_m: float,
    step_m: float = 0.005,
) -> np.ndarray:
    """Ranges to the first occupied truth cell along each beam, by dense marching (a slow,
    obvious reference for the PyBullet lidar)."""
    x, y, yaw = pose
    d = np.arange(0.0, max_range_m, step_m)
    out = np.full(angles_rad.size, max_range_m)
    h, w = truth.occupied.shape
    for k, a in enumerate(yaw + angles_rad):
        px, py = x + d * math.cos(a), y + d * math.sin(a)
        r = np.floor(py / truth.resolution_m).astype(int) - truth.j0
        c = np.floor(px / truth.resolution_m).astype(int) - truth.i0
        inside = (r >= 0) & (r < h) & (c >= 0) & (c < w)
        hit = ~inside
        hit[inside] = truth.occupied[r[inside], c[inside]]
        first = np.flatnonzero(hit)
        if first.size:
            out[k] = d[first[0]]
    return out
