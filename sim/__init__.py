"""The robots' bodies and sensors: worlds, PyBullet scene, lidar, motion and the sim node."""
