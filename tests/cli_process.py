"""`python -m segprep ARGS` as a child process, without paying the interpreter's start-up for every command.

A fresh `python -m segprep` spends ~1.5 s importing typer, numpy and zarr before its command starts, and ~4.5 s
more when the command imports torch (2.14, CUDA build): on 2 cores that is most of what a robustness case
costs. So each pytest worker keeps one server process that has imported them once and does nothing else (one
thread, no command run). Every command is a fork of it that runs exactly what `python -m segprep` runs
(segprep.__main__ through runpy) with the given argv, environment, working directory, file size limit and
capabilities, in a process of its own: own pid, stdout / stderr pipes, exit status, signals and atexit
handlers. It exits as the interpreter does but without the module teardown (see _run_command).

    p = start(["masks", ...], env=..., fsize=..., drop_dac=...)   # a Popen-like handle (text mode)
    r = run(["calib", ...])                                        # a subprocess.CompletedProcess

SEGPREP_TEST_FRESH_PROCESS=1 makes both start a fresh interpreter per command instead (subprocess.Popen).

Run as a script, this module is that server: `python cli_process.py SOCKET`.
"""

from __future__ import annotations

import ctypes
import gc
import json
import os
import resource
import select
import selectors
import signal
import socket
import struct
import subprocess
import sys
import tempfile
import time

FRESH_ENV = "SEGPREP_TEST_FRESH_PROCESS"
_PR_CAPBSET_DROP, _CAP_DAC_OVERRIDE, _CAP_DAC_READ_SEARCH = 24, 1, 2
_LIBC = ctypes.CDLL(None, use_errno=True)  # loaded here: a preexec_fn between fork and exec only calls prctl


def drop_dac_override() -> None:
    """For root: without CAP_DAC_OVERRIDE / CAP_DAC_READ_SEARCH a process obeys permission bits (chmod a-w).
    Dropped from the bounding set (what a later exec keeps) and from this process's own sets (a fork runs on
    without an exec)."""
    for cap in (_CAP_DAC_OVERRIDE, _CAP_DAC_READ_SEARCH):
        if _LIBC.prctl(_PR_CAPBSET_DROP, cap, 0, 0, 0) != 0:
            raise OSError(ctypes.get_errno(), "prctl(PR_CAPBSET_DROP) failed")
    header = (ctypes.c_uint32 * 2)(0x20080522, 0)  # _LINUX_CAPABILITY_VERSION_3, this process
    sets = (ctypes.c_uint32 * 6)()  # 2 x (effective, permitted, inheritable)
    if _LIBC.capget(header, sets) != 0:
        raise OSError(ctypes.get_errno(), "capget failed")
    mask = ~((1 << _CAP_DAC_OVERRIDE) | (1 << _CAP_DAC_READ_SEARCH)) & 0xFFFFFFFF
    sets[0] &= mask
    sets[1] &= mask
    if _LIBC.capset(header, sets) != 0:
        raise OSError(ctypes.get_errno(), "capset failed")


def _limits(fsize: int | None, drop_dac: bool) -> None:
    if fsize is not None:
        resource.setrlimit(resource.RLIMIT_FSIZE, (fsize, fsize))
    if drop_dac and os.geteuid() == 0:
        drop_dac_override()


def _text(data: bytes) -> str:
    """What subprocess's text mode gives: decoded, universal newlines."""
    return data.decode().replace("\r\n", "\n").replace("\r", "\n")


# ---- client -------------------------------------------------------------------------------------------

class ForkedProcess:
    """The part of subprocess.Popen (text mode, stdout and stderr piped) that the tests use."""

    def __init__(self, args: list[str], env: dict, cwd: str, fsize: int | None, drop_dac: bool,
                 new_session: bool = False):
        self.args = [sys.executable, "-m", "segprep", *args]
        self.returncode: int | None = None
        out_r, out_w = os.pipe()
        err_r, err_w = os.pipe()
        self._conn = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        try:
            self._conn.connect(_server())
            req = json.dumps({"argv": list(args), "env": env, "cwd": cwd, "fsize": fsize,
                              "drop_dac": drop_dac, "new_session": new_session}).encode()
            socket.send_fds(self._conn, [struct.pack("!I", len(req))], [out_w, err_w])
            self._conn.sendall(req)
        finally:
            os.close(out_w)
            os.close(err_w)
        self._buf = bytearray()  # what the server sent and was not read yet: "PID\n", later "STATUS\n"
        self.pid = int(self._line())
        self._pipes = {out_r: bytearray(), err_r: bytearray()}
        self._out, self._err = out_r, err_r
        self._open = {out_r, err_r}  # read ends not yet at EOF

    def __del__(self):
        for fd in getattr(self, "_open", ()):
            os.close(fd)

    def _line(self, block: bool = True) -> bytes | None:
        """The server's next line; None if block is False and it has not arrived."""
        while b"\n" not in self._buf:
            if not block and not select.select([self._conn], [], [], 0)[0]:
                return None
            chunk = self._conn.recv(64)
            if not chunk:
                raise RuntimeError("the segprep test server ended before the command's exit status")
            self._buf += chunk
        line, _, rest = bytes(self._buf).partition(b"\n")
        self._buf = bytearray(rest)
        return line

    def _got_status(self, line: bytes | None) -> None:
        if line is not None:
            self.returncode = int(line)
            self._conn.close()

    def poll(self) -> int | None:
        if self.returncode is None:
            self._got_status(self._line(block=False))
        return self.returncode

    def wait(self, timeout: float | None = None) -> int:
        if self.returncode is None:
            self._conn.settimeout(timeout)
            try:
                line = self._line()
            except socket.timeout:
                raise subprocess.TimeoutExpired(self.args, timeout) from None
            finally:
                self._conn.settimeout(None)
            self._got_status(line)
        return self.returncode

    def communicate(self, input=None, timeout: float | None = None) -> tuple[str, str]:
        assert input is None, "stdin is /dev/null"
        deadline = None if timeout is None else time.monotonic() + timeout
        with selectors.DefaultSelector() as sel:
            for fd in self._pipes:
                sel.register(fd, selectors.EVENT_READ)
            while sel.get_map():
                left = None if deadline is None else deadline - time.monotonic()
                if left is not None and left <= 0:
                    raise subprocess.TimeoutExpired(self.args, timeout)
                for key, _ in sel.select(left):
                    chunk = os.read(key.fd, 1 << 16)
                    if chunk:
                        self._pipes[key.fd] += chunk
                    else:
                        sel.unregister(key.fd)
                        os.close(key.fd)
                        self._open.discard(key.fd)
        self.wait(None if deadline is None else max(0.0, deadline - time.monotonic()))
        return _text(bytes(self._pipes[self._out])), _text(bytes(self._pipes[self._err]))

    def send_signal(self, sig: int) -> None:
        if self.poll() is None:
            os.kill(self.pid, sig)

    def kill(self) -> None:
        self.send_signal(signal.SIGKILL)

    def terminate(self) -> None:
        self.send_signal(signal.SIGTERM)


_state: dict = {}


def _server() -> str:
    """The socket of this process's server, started on first use (its imports take a few seconds, once)."""
    if _state.get("pid") != os.getpid() or _state["proc"].poll() is not None:  # none yet, or it died
        d = tempfile.mkdtemp(prefix="segprep-cli-")
        path = os.path.join(d, "socket")
        env = {**os.environ, "OMP_NUM_THREADS": os.environ.get("OMP_NUM_THREADS", "1")}
        proc = subprocess.Popen([sys.executable, os.path.abspath(__file__), path], stdin=subprocess.PIPE,
                                stdout=subprocess.PIPE, env=env)
        if proc.stdout.readline().strip() != b"ready":
            raise RuntimeError(f"the segprep test server did not start (exit {proc.wait()})")
        _state.update(pid=os.getpid(), proc=proc, path=path)  # proc.stdin: the server exits at its EOF
    return _state["path"]


def start(args, *, env: dict | None = None, cwd=None, fsize: int | None = None, drop_dac: bool = False,
          new_session: bool = False):
    """`python -m segprep ARGS`, started (stdout and stderr piped, text mode, stdin /dev/null): a fork of this
    worker's server, or a subprocess.Popen with SEGPREP_TEST_FRESH_PROCESS=1. `fsize`: RLIMIT_FSIZE in the
    child (a full disk); `drop_dac`: as root, the child obeys permission bits; `new_session`: the child leads
    its own process group (os.killpg(p.pid, sig) signals it and its children, as a cluster scheduler does)."""
    args = [str(a) for a in args]
    env = dict(os.environ if env is None else env)
    cwd = os.path.abspath(cwd if cwd is not None else os.getcwd())
    if os.environ.get(FRESH_ENV) == "1":
        return subprocess.Popen([sys.executable, "-m", "segprep", *args], stdin=subprocess.DEVNULL,
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env, cwd=cwd,
                                preexec_fn=(lambda: _limits(fsize, drop_dac)) if fsize or drop_dac else None,
                                start_new_session=new_session)
    return ForkedProcess(args, env, cwd, fsize, drop_dac, new_session)


def run(args, *, timeout: float | None = 600, **kw) -> subprocess.CompletedProcess:
    """`python -m segprep ARGS` to completion (see start)."""
    p = start(args, **kw)
    try:
        out, err = p.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        p.kill()
        p.communicate()
        raise
    return subprocess.CompletedProcess(p.args, p.returncode, out, err)


# ---- server -------------------------------------------------------------------------------------------

def _serve(path: str) -> dict | None:
    """Accept commands until stdin closes. Returns (in a forked child only) the request the child must run."""
    # what every command would import first; nothing is run, so no thread exists when the server forks
    import numpy  # noqa: F401
    import torch  # noqa: F401
    import zarr  # noqa: F401

    import segprep.cli.main  # noqa: F401
    import torch._dynamo  # noqa: F401  (torch.optim's first optimizer imports it: 1-2 s per train command)

    listener = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    listener.bind(path)
    listener.listen(64)
    wake_r, wake_w = os.pipe()
    os.set_blocking(wake_w, False)
    signal.set_wakeup_fd(wake_w)
    signal.signal(signal.SIGCHLD, lambda *_: None)  # a handler, so that SIGCHLD wakes the selector
    sel = selectors.DefaultSelector()
    for f in (listener, wake_r, sys.stdin):
        sel.register(f, selectors.EVENT_READ)
    gc.freeze()  # the imports' objects stay out of the children's collections
    print("ready", flush=True)
    waiting: dict[int, socket.socket] = {}  # pid -> the client's connection, told the exit status
    while True:
        for key, _ in sel.select():
            if key.fileobj is sys.stdin:
                if not os.read(sys.stdin.fileno(), 1024):  # the pytest worker is gone
                    return None
            elif key.fileobj is listener:
                conn, _ = listener.accept()
                head, fds, _, _ = socket.recv_fds(conn, 4, 2)
                (n,) = struct.unpack("!I", head)
                body = b""
                while len(body) < n:
                    chunk = conn.recv(n - len(body))
                    if not chunk:
                        break  # the client went away mid-request
                    body += chunk
                if len(body) < n:
                    for fd in fds:
                        os.close(fd)
                    conn.close()
                    continue
                pid = os.fork()
                if pid == 0:
                    signal.set_wakeup_fd(-1)
                    signal.signal(signal.SIGCHLD, signal.SIG_DFL)
                    for f in (sel, listener, conn):
                        f.close()
                    for fd in (wake_r, wake_w):
                        os.close(fd)
                    return {**json.loads(body), "fds": fds}
                for fd in fds:
                    os.close(fd)
                conn.sendall(b"%d\n" % pid)
                waiting[pid] = conn
            else:
                os.read(wake_r, 4096)
                while waiting:
                    pid, status = os.waitpid(-1, os.WNOHANG)
                    if pid == 0:
                        break
                    conn = waiting.pop(pid)
                    try:
                        conn.sendall(b"%d\n" % os.waitstatus_to_exitcode(status))
                    except OSError:
                        pass  # the client went away
                    conn.close()


def _run_command(req: dict) -> None:
    """In the forked child: become `python -m segprep ARGV`, then exit as the interpreter would (below)."""
    import atexit
    import runpy
    import threading

    null = os.open(os.devnull, os.O_RDONLY)
    os.dup2(null, 0)
    os.close(null)
    out, err = req["fds"]
    os.dup2(out, 1)
    os.dup2(err, 2)
    os.close(out)
    os.close(err)
    os.environ.clear()
    os.environ.update(req["env"])
    os.chdir(req["cwd"])
    sys.path[0] = req["cwd"]  # as `python -m` sets it
    _limits(req["fsize"], req["drop_dac"])
    if req["new_session"]:
        os.setsid()
    sys.argv = ["-m", *req["argv"]]
    code = 0
    try:
        runpy.run_module("segprep", run_name="__main__", alter_sys=True)
    except SystemExit as e:
        if e.code is None or isinstance(e.code, int):
            code = e.code or 0
        else:
            print(e.code, file=sys.stderr)
            code = 1
    except BaseException:
        sys.excepthook(*sys.exc_info())
        code = 1
    # The interpreter's exit without its module teardown: that would touch every object inherited from the
    # server and copy each page (~0.9 s with torch loaded). Threads are joined, atexit handlers run and the
    # command's own garbage (gc.freeze() left the server's out) is collected with its finalizers, as at exit.
    threading._shutdown()
    atexit._run_exitfuncs()
    gc.collect()
    for f in (sys.stdout, sys.stderr):
        f.flush()
    os._exit(code)


if __name__ == "__main__":
    request = _serve(sys.argv[1])
    if request is None:
        os.unlink(sys.argv[1])
        os.rmdir(os.path.dirname(sys.argv[1]))
    else:
        _run_command(request)
