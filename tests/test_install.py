"""The wheel installs under one namespace: beside a package with a top-level `agents` module, in
a fresh virtual environment, `import fleetmap` works and `fleetmap run` runs."""

import shutil
import subprocess
import sys
import sysconfig
import textwrap
import venv
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent

pytestmark = [pytest.mark.slow, pytest.mark.network, pytest.mark.sim]


def _sh(*argv, **kwargs) -> subprocess.CompletedProcess:
    done = subprocess.run(argv, capture_output=True, text=True, **kwargs)
    assert done.returncode == 0, f"{argv}: {done.stdout[-1500:]}{done.stderr[-1500:]}"
    return done


def _not_source(folder: str, names: list[str]) -> set[str]:
    """What a copy of the checkout leaves out: caches anywhere, venvs and outputs at its root."""
    skip = {n for n in names if n == "__pycache__" or n.endswith(".egg-info")}
    if Path(folder) == ROOT:
        skip |= {".git", ".venv", "venv", "build", "site", "runs"} | {
            n for n in names if n.startswith("out")
        }
    return skip


@pytest.fixture(scope="module")
def fresh_venv(tmp_path_factory) -> Path:
    """A new venv holding the fleetmap wheel and a package named `agents` of its own; the
    dependencies come from this interpreter's site-packages (a .pth line, which runs none of
    that folder's own .pth files, so this checkout's editable install stays out)."""
    work = tmp_path_factory.mktemp("install")
    source = work / "source"  # a copy, so the build leaves nothing in the checkout
    shutil.copytree(ROOT, source, ignore=_not_source)
    _sh(
        sys.executable,
        "-m",
        "pip",
        "wheel",
        "--no-deps",
        "--no-build-isolation",
        "-q",
        "-w",
        str(work / "dist"),
        str(source),
        timeout=300,
    )
    wheel = next((work / "dist").glob("fleetmap-*.whl"))
    other = work / "other"
    (other / "agents").mkdir(parents=True)
    (other / "agents" / "__init__.py").write_text("WHOSE = 'another package'\n")
    (other / "pyproject.toml").write_text(
        textwrap.dedent("""
        [build-system]
        requires = ["setuptools>=68"]
        build-backend = "setuptools.build_meta"
        [project]
        name = "other-agents"
        version = "1.0"
        [tool.setuptools]
        packages = ["agents"]
    """)
    )
    env_dir = work / "venv"
    venv.EnvBuilder(with_pip=False).create(env_dir)
    python = env_dir / "bin" / "python"
    site = Path(
        _sh(
            str(python), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"
        ).stdout.strip()
    )
    (site / "deps.pth").write_text(sysconfig.get_paths()["purelib"] + "\n")
    for package in (wheel, other):
        _sh(
            str(python),
            "-m",
            "pip",
            "install",
            "--no-deps",
            "--no-build-isolation",
            "-q",
            str(package),
            timeout=300,
        )
    return env_dir


def test_fleetmap_imports_beside_a_top_level_agents_package(fresh_venv, tmp_path):
    python = fresh_venv / "bin" / "python"
    out = _sh(
        str(python),
        "-P",
        "-c",
        textwrap.dedent("""
        import agents, fleetmap, fleetmap.agents.agent, fleetmap.merger.strategies
        print(agents.WHOSE, fleetmap.__version__, fleetmap.agents.__file__)
    """),
        cwd=tmp_path,
    ).stdout
    assert out.startswith("another package 0.1.0 ")
    assert f"{fresh_venv}/lib/" in out and "/site-packages/fleetmap/agents/" in out


def test_fleetmap_run_works_from_the_wheel(fresh_venv, tmp_path):
    done = _sh(
        str(fresh_venv / "bin" / "fleetmap"),
        "run",
        "--robots",
        "1",
        "--max-sim-time",
        "3",
        "--quiet",
        "--out",
        str(tmp_path / "run"),
        cwd=tmp_path,
        timeout=600,
    )
    assert "end: max_sim_time at 3.0 s sim" in done.stdout
    assert (tmp_path / "run" / "metrics.json").is_file()
