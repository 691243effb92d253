"""Nodes forked from a zygote behave as nodes started as their own interpreters: exit codes,
signals, logs, process groups, and the end of the zygote ending them."""

import os
import signal
import subprocess
import time
from pathlib import Path

import pytest

from fleetmap.experiments.launcher import LOST, ExecLauncher, ForkLauncher, node_start_mode
from fleetmap.experiments.orchestrator import PYTHON_ARGV, fleetmap_env
from fleetmap.transport.bus import free_tcp_port


def _ended(pid: int, within_s: float = 5.0) -> bool:
    """The process is gone, or a zombie (an orphan whose new parent has not reaped it yet:
    in a container that may be never)."""
    deadline = time.monotonic() + within_s
    while time.monotonic() < deadline:
        try:
            state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
        except FileNotFoundError:
            return True
        if state == "Z":
            return True
        time.sleep(0.05)
    return False


@pytest.fixture
def zygote(tmp_path):
    launcher = ForkLauncher(
        PYTHON_ARGV, fleetmap_env(PYTHONUNBUFFERED="1"), tmp_path / "zygote.log"
    )
    yield launcher
    launcher.close()


@pytest.fixture(params=["fork", "exec"])
def launcher(request, tmp_path):
    env = fleetmap_env(PYTHONUNBUFFERED="1")
    made = (
        ForkLauncher(PYTHON_ARGV, env, tmp_path / "zygote.log")
        if request.param == "fork"
        else ExecLauncher(PYTHON_ARGV, env)
    )
    yield made
    made.close()


def test_a_node_exits_with_the_command_s_code_and_its_output_in_its_log(launcher, tmp_path):
    helped = launcher.start(["--help"], tmp_path / "help.log")
    wrong = launcher.start(["no-such-command"], tmp_path / "wrong.log")
    missing = launcher.start(
        ["sim", "--config", str(tmp_path / "absent.toml")], tmp_path / "missing.log"
    )
    assert helped.wait(timeout=60) == 0
    assert "usage: fleetmap" in (tmp_path / "help.log").read_text()
    assert wrong.wait(timeout=60) == 2  # argparse's code for a bad command line
    assert "invalid choice: 'no-such-command'" in (tmp_path / "wrong.log").read_text()
    assert missing.wait(timeout=60) != 0
    assert "absent.toml" in (tmp_path / "missing.log").read_text()
    assert (helped.poll(), wrong.returncode) == (0, 2)


@pytest.mark.network
def test_a_killed_node_reports_the_signal_and_has_its_own_process_group(launcher, tmp_path):
    router = launcher.start(
        ["router", "--listen", f"tcp/127.0.0.1:{free_tcp_port()}"], tmp_path / "router.log"
    )
    try:
        with pytest.raises(subprocess.TimeoutExpired):
            router.wait(timeout=1.0)  # a router runs until it is stopped
        assert router.poll() is None
        assert os.getpgid(router.pid) == router.pid != os.getpgid(0)
    finally:
        os.killpg(router.pid, signal.SIGKILL)
    assert router.wait(timeout=30) == -signal.SIGKILL


@pytest.mark.network
def test_the_zygote_s_end_ends_the_nodes_it_forked(zygote, tmp_path):
    router = zygote.start(
        ["router", "--listen", f"tcp/127.0.0.1:{free_tcp_port()}"], tmp_path / "router.log"
    )
    time.sleep(0.5)
    zygote.close()
    assert router.returncode == -signal.SIGKILL
    assert _ended(router.pid)


@pytest.mark.network
def test_nodes_of_a_zygote_that_died_are_ended_and_reported_lost(zygote, tmp_path):
    router = zygote.start(
        ["router", "--listen", f"tcp/127.0.0.1:{free_tcp_port()}"], tmp_path / "router.log"
    )
    zygote.proc.kill()
    assert router.wait(timeout=30) == LOST
    assert _ended(router.pid)
    with pytest.raises(RuntimeError, match="the node launcher exited with code -9"):
        zygote.start(["--help"], tmp_path / "help.log")


def test_each_request_is_a_fork_of_the_one_zygote(zygote, tmp_path):
    first = zygote.start(["--help"], tmp_path / "a.log")
    second = zygote.start(["--help"], tmp_path / "b.log")
    assert (first.wait(timeout=60), second.wait(timeout=60)) == (0, 0)
    assert first.pid != second.pid
    assert zygote.proc.poll() is None  # it serves on until closed


def test_the_node_start_setting_is_checked(monkeypatch):
    monkeypatch.setenv("FLEETMAP_NODE_START", "exec")
    assert node_start_mode() == "exec"
    monkeypatch.setenv("FLEETMAP_NODE_START", "spawn")
    with pytest.raises(ValueError, match="FLEETMAP_NODE_START must be fork or exec"):
        node_start_mode()
    monkeypatch.delenv("FLEETMAP_NODE_START")
    assert node_start_mode() == "fork"
