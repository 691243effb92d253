"""What the bits of a run depend on besides its configuration: the versions of the packages that
compute its numbers, the Python, the C library, and whether the CPU has FMA (glibc picks its
sin, cos, exp, log and atan2 by it: 1 ulp apart in about 0.07 % of calls here).

The code keeps NumPy's and OpenBLAS's CPU-dispatched paths out of a run's numbers
(tests/test_machine_independence.py), so machines that agree on these give the same bits. Each
run folder gets environment.json; a sweep's rows carry the environment's id and the sweep warns
when it resumes or collects rows of another environment."""

from __future__ import annotations

import hashlib
import json
import os
import platform
from importlib import metadata
from typing import Any

# Packages whose versions can change a run's numbers or bytes (zstandard: the compressed sizes).
NUMERIC_PACKAGES = (
    "numpy",
    "numba",
    "llvmlite",
    "scipy",
    "gtsam",
    "pybullet",
    "msgpack",
    "zstandard",
)
# Settings that switch the CPU paths of NumPy, OpenBLAS, glibc or numba: recorded when set.
CPU_SETTINGS = (
    "NPY_DISABLE_CPU_FEATURES",
    "OPENBLAS_CORETYPE",
    "GLIBC_TUNABLES",
    "NUMBA_CPU_NAME",
    "NUMBA_CPU_FEATURES",
)


def _version(package: str) -> str | None:
    try:
        return metadata.version(package)
    except metadata.PackageNotFoundError:
        return None


def _cpu_features() -> dict[str, bool]:
    try:  # numpy 2 moved its core to the private numpy._core
        from numpy._core._multiarray_umath import __cpu_features__
    except ImportError:  # numpy 1.26
        from numpy.core._multiarray_umath import __cpu_features__
    return dict(__cpu_features__)


def numeric_environment() -> dict[str, Any]:
    """The facts a run's bits depend on (beyond its configuration), as plain JSON values."""
    arch = platform.machine()
    fma = _cpu_features().get("FMA3", False) if arch in ("x86_64", "AMD64") else None
    return {
        "python": platform.python_version(),
        "machine": arch,
        "libc": " ".join(platform.libc_ver()).strip(),
        "fma": fma,  # None: not an x86 machine (arm64 always fuses)
        "packages": {p: _version(p) for p in NUMERIC_PACKAGES},
        "cpu_settings": {k: os.environ[k] for k in CPU_SETTINGS if k in os.environ},
    }


def environment_id(env: dict[str, Any]) -> str:
    """A short name for an environment: the first 12 hex digits of its canonical JSON's hash."""
    text = json.dumps(env, sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()[:12]


def machine_facts() -> dict[str, Any]:
    """For the record, not for the id: the CPU's model, cores and NumPy's SIMD features on."""
    model = platform.processor()
    try:
        with open("/proc/cpuinfo") as f:
            model = next(
                (
                    line.split(":", 1)[1].strip()
                    for line in f
                    if line.startswith(("model name", "Model"))
                ),
                model,
            )
    except OSError:
        pass
    return {
        "cpu": model,
        "cores": os.cpu_count(),
        "numpy_simd": sorted(k for k, v in _cpu_features().items() if v),
    }


def environment_record() -> dict[str, Any]:
    """What a run folder's environment.json holds."""
    env = numeric_environment()
    return {"id": environment_id(env), "numeric": env, "machine": machine_facts()}


def differences(a: dict[str, Any], b: dict[str, Any], prefix: str = "") -> list[str]:
    """Where two environments differ, as "key: a -> b" lines (nested keys dotted)."""
    out = []
    for k in sorted(set(a) | set(b)):
        va, vb = a.get(k), b.get(k)
        if isinstance(va, dict) and isinstance(vb, dict):
            out += differences(va, vb, f"{prefix}{k}.")
        elif va != vb:
            out.append(f"{prefix}{k}: {va} -> {vb}")
    return out
