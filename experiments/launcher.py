"""Starting a run's nodes: forked from one process that has already imported and loaded what
they all need (a zygote), or each as a fresh interpreter.

Each node otherwise spends about 2.3 s of CPU before it does anything (on a 2-core machine at
2.0 GHz): 1.1 s importing NumPy, numba, Zenoh and PyBullet, and 1.2 s loading the same numba
kernels. A 4-robot run starts 6 nodes at once, so that was about 7 s of its start-up. The
zygote pays it once per run and forks each node in milliseconds.

The zygote is started per run with the nodes' environment (so settings read at import, such as
NUMBA_NUM_THREADS or NPY_DISABLE_CPU_FEATURES, are the run's), and forks only while it is
alone: no Python thread, no Zenoh session, nothing opened yet. A forked node is the process the
command `python -m fleetmap ROLE ...` would have been: same code, same configuration, same
outputs. Its CPU time (`compute_s` in metrics.json) counts from the fork.

FLEETMAP_NODE_START=exec starts every node as its own interpreter instead (the default where
os.fork is missing).

The protocol, one JSON object per line: the orchestrator writes {"argv": [...], "log": PATH}
to the zygote's stdin; the zygote answers {"pid": N} for each, in order, and {"exited": N,
"code": C} when a node ends (C as subprocess's returncode: negative for a signal).
"""

from __future__ import annotations

import json
import os
import select
import signal
import subprocess
import sys
import threading
import time
import traceback
from pathlib import Path

REAP_PERIOD_S = 0.02  # how often the zygote looks for nodes that ended
STARTUP_LIMIT_S = 120.0  # the zygote's imports and kernel loading, on a loaded machine
LOST = 255  # the returncode of a node whose zygote went away before it ended


def node_start_mode() -> str:
    """ "fork" (through a zygote) or "exec" (FLEETMAP_NODE_START, default fork where it can)."""
    mode = os.environ.get("FLEETMAP_NODE_START", "fork" if hasattr(os, "fork") else "exec")
    if mode not in ("fork", "exec"):
        raise ValueError(f"FLEETMAP_NODE_START must be fork or exec, got {mode!r}")
    if mode == "fork" and not hasattr(os, "fork"):
        raise ValueError("FLEETMAP_NODE_START=fork needs os.fork, which this platform lacks")
    return mode


class ExecLauncher:
    """Every node a fresh interpreter: `python -P -m fleetmap ARGV`."""

    def __init__(self, python_argv: list[str], env: dict[str, str]):
        self.python_argv = python_argv
        self.env = env

    def start(self, argv: list[str], log_path: Path) -> subprocess.Popen:
        with open(log_path, "w") as log_file:  # the child holds its own copy
            proc = subprocess.Popen(
                [*self.python_argv, "-m", "fleetmap", *argv],
                stdout=log_file,
                stderr=subprocess.STDOUT,
                env=self.env,
                start_new_session=True,
            )
        proc.log_path = log_path  # type: ignore[attr-defined]
        return proc

    def close(self) -> None:
        pass


class ForkedNode:
    """A node the zygote forked: the parts of subprocess.Popen the orchestrator uses."""

    def __init__(self, pid: int, log_path: Path, launcher: ForkLauncher):
        self.pid = pid
        self.log_path = log_path
        self._launcher = launcher

    @property
    def returncode(self) -> int | None:
        return self._launcher.exit_codes.get(self.pid)

    def poll(self) -> int | None:
        return self.returncode

    def wait(self, timeout: float | None = None) -> int:
        with self._launcher.changed:
            if not self._launcher.changed.wait_for(lambda: self.returncode is not None, timeout):
                raise subprocess.TimeoutExpired(f"node {self.pid}", timeout or 0.0)
        return self.returncode  # type: ignore[return-value]


class ForkLauncher:
    """A zygote for one run; start() forks a node from it."""

    def __init__(self, python_argv: list[str], env: dict[str, str], log_path: Path):
        with open(log_path, "w") as log_file:
            self.proc = subprocess.Popen(
                [*python_argv, "-m", "fleetmap.experiments.launcher"],
                stdin=subprocess.PIPE,
                stdout=subprocess.PIPE,
                stderr=log_file,
                env=env,
                start_new_session=True,
            )
        self.log_path = log_path
        self.exit_codes: dict[int, int] = {}
        self.changed = threading.Condition()
        self._pids: list[int] = []  # answers to start(), in order
        self._started: list[int] = []
        self._error: str | None = None
        self._reader = threading.Thread(target=self._read, name="zygote-reader", daemon=True)
        self._reader.start()

    def start(self, argv: list[str], log_path: Path) -> ForkedNode:
        """Fork `fleetmap ARGV` with its output into log_path; waits for its pid (the
        first call waits for the zygote's imports and kernel loading)."""
        assert self.proc.stdin is not None
        try:
            self.proc.stdin.write(
                (json.dumps({"argv": argv, "log": str(log_path)}) + "\n").encode()
            )
            self.proc.stdin.flush()
        except BrokenPipeError:
            pass  # the zygote is gone: its exit code is reported below
        with self.changed:
            if not self.changed.wait_for(lambda: self._pids or self._error, STARTUP_LIMIT_S):
                raise RuntimeError(
                    f"the node launcher did not start {argv[0]} within "
                    f"{STARTUP_LIMIT_S:.0f} s; see {self.log_path}"
                )
            if not self._pids:
                raise RuntimeError(f"the node launcher {self._error}; see {self.log_path}")
            pid = self._pids.pop(0)
            self._started.append(pid)
            return ForkedNode(pid, log_path, self)

    def close(self) -> None:
        """End the zygote: it kills any node still running, as a run's end does."""
        if self.proc.stdin is not None and not self.proc.stdin.closed:
            try:
                self.proc.stdin.close()
            except BrokenPipeError:
                pass
        try:
            self.proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
        self._reader.join(timeout=5)

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            msg = json.loads(line)
            with self.changed:
                if "pid" in msg:
                    self._pids.append(msg["pid"])
                elif "exited" in msg:
                    self.exit_codes[msg["exited"]] = msg["code"]
                self.changed.notify_all()
        code = self.proc.wait()
        with self.changed:  # the zygote is gone: nodes not reported ended are lost
            self._error = f"exited with code {code}"
            for pid in self._started:
                if pid not in self.exit_codes:
                    kill_node(pid)
                    self.exit_codes[pid] = LOST
            self.changed.notify_all()


def kill_node(pid: int) -> None:
    """SIGKILL a node and its process group (it may not have made its group yet)."""
    for kill in (os.killpg, os.kill):
        try:
            kill(pid, signal.SIGKILL)
        except (ProcessLookupError, PermissionError):
            pass


Node = subprocess.Popen | ForkedNode  # a started node: poll, wait, returncode, pid, log_path
Launcher = ExecLauncher | ForkLauncher


def make_launcher(python_argv: list[str], env: dict[str, str], log_dir: Path) -> Launcher:
    """The launcher FLEETMAP_NODE_START asks for (README: Benchmarks, start-up)."""
    if node_start_mode() == "exec":
        from fleetmap.gridmap.warmup import warm_kernels

        warm_kernels()  # fill the numba cache here once, not in N + 2 interpreters at once
        return ExecLauncher(python_argv, env)
    return ForkLauncher(python_argv, env, log_dir / "launcher.log")  # the zygote loads them


# The zygote's side.


def _preload() -> None:
    """Import every node's modules and load the numba kernels they share."""
    import fleetmap.agents.node  # noqa: F401
    import fleetmap.experiments.cli  # noqa: F401
    import fleetmap.merger.node  # noqa: F401
    import fleetmap.sim.node  # noqa: F401
    from fleetmap.gridmap.warmup import warm_kernels

    warm_kernels()
    if threading.active_count() != 1:  # forking a process with threads is not safe
        raise RuntimeError(
            f"the zygote has {threading.active_count()} Python threads after "
            "its imports; set FLEETMAP_NODE_START=exec"
        )


def _run_child(argv: list[str], log_path: str) -> None:
    """In the forked child: become the node `fleetmap ARGV`, then exit with its code."""
    code = 1
    try:
        os.setsid()  # its own process group, as start_new_session gives an exec'd node
        log_fd = os.open(log_path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
        os.dup2(log_fd, 1)
        os.dup2(log_fd, 2)
        os.close(log_fd)
        null_fd = os.open(os.devnull, os.O_RDONLY)
        os.dup2(null_fd, 0)  # not the zygote's request pipe
        os.close(null_fd)
        signal.signal(signal.SIGINT, signal.default_int_handler)
        _name_process(argv)
        import logging

        from fleetmap.experiments.cli import main

        sys.argv = ["fleetmap", *argv]
        try:
            code = main(argv)
        except SystemExit as e:  # argparse's errors and --help
            code = e.code if isinstance(e.code, int) else (0 if e.code is None else 1)
        logging.shutdown()
    except BaseException:
        traceback.print_exc()
    finally:
        for stream in (sys.stdout, sys.stderr):
            try:
                stream.flush()
            except (OSError, ValueError):
                pass
        os._exit(code)


def _name_process(argv: list[str]) -> None:
    """Name the node for ps and top (Linux: its comm, 15 bytes), which would otherwise show
    every node as the zygote: fleetmap-sim, fleetmap-merger, fleetmap-<robot id>."""
    if not sys.platform.startswith("linux"):
        return
    import ctypes

    name = argv[argv.index("--id") + 1] if "--id" in argv else argv[0]
    pr_set_name = 15
    libc = ctypes.CDLL(None, use_errno=True)
    libc.prctl(pr_set_name, f"fleetmap-{name}".encode()[:15], 0, 0, 0)


def serve() -> None:
    """The zygote: preload, then fork a node per request line until stdin ends; report each
    node's pid and, when it ends, its exit code. At the end of stdin, kill the nodes left."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the orchestrator ends it, not a Ctrl-C
    replies = _Replies(os.dup(1))
    os.dup2(2, 1)  # anything else printed goes to the zygote's log, not into the replies
    _preload()
    running: set[int] = set()
    pending = b""
    open_input = True
    while open_input or running:
        if open_input:
            ready, _, _ = select.select([0], [], [], REAP_PERIOD_S)
            if ready:
                chunk = os.read(0, 65536)
                open_input = bool(chunk)
                pending += chunk
                *lines, pending = pending.split(b"\n")
                for line in filter(None, lines):
                    request = json.loads(line)
                    pid = os.fork()
                    if pid == 0:
                        replies.file.close()
                        _run_child(request["argv"], request["log"])
                    running.add(pid)
                    replies.send({"pid": pid})
                if not open_input:
                    for pid in running:
                        kill_node(pid)
        else:
            time.sleep(REAP_PERIOD_S)
        _reap(running, replies)


def _reap(running: set[int], replies: _Replies) -> None:
    while running:
        pid, status = os.waitpid(-1, os.WNOHANG)
        if pid == 0:
            return
        running.discard(pid)
        replies.send({"exited": pid, "code": os.waitstatus_to_exitcode(status)})


class _Replies:
    """The zygote's answers to the orchestrator, which may be gone (killed): then its stdin has
    ended too, and the zygote only ends the nodes it forked."""

    def __init__(self, fd: int):
        self.file = os.fdopen(fd, "w", buffering=1)
        self.open = True

    def send(self, msg: dict) -> None:
        if self.open:
            try:
                self.file.write(json.dumps(msg) + "\n")
            except BrokenPipeError:
                self.open = False


if __name__ == "__main__":
    serve()
