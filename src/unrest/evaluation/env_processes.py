"""Envs in processes of their own, stepped in lockstep from one process that batches the policy.

An env that holds fewer instances per process than an evaluation's ``n_envs`` (the town:
libsumo runs one SUMO per process) runs each of its envs in an env process; the evaluating
process (the command's own, or an evaluation worker) steps them in lockstep and calls the
policy once per step on their stacked observations, so a sequence policy runs at batch N
instead of batch 1 per process. Where a town step's CPU time goes (tiny UNREST, one thread,
``benchmarks/README.md``): the policy's ``act`` 0.80 ms at batch 1 and 1.0 ms at batch 8, the
env's ``step`` 0.54 ms, a step's round trip over the pipe 0.04 ms (both ends): batching
the policy is the gain, and the pipe costs little beside it.

``EnvProcess`` is a ``gym.Env`` to ``unrest.rollout.lockstep``; its ``step_async`` /
``step_wait`` let lockstep send every row its action before it waits on any, so the env
processes step at the same time. Its errors (the env raised, the process died) are an
``EnvProcessError`` carrying the env seed of the episode it ran, so that an executor charges
that episode and no other. An env process is started with ``python -c``, not
multiprocessing's "spawn", which would re-import the parent's main module (torch and all) in
every one, and it dies with its parent (``die_with_parent``).
"""

from __future__ import annotations

import contextlib
import ctypes
import os
import pickle
import signal
import socket
import subprocess
import sys
import threading
import time
from multiprocessing.connection import Connection
from typing import Any

import gymnasium as gym

import unrest.envs

PR_SET_PDEATHSIG = 1  # from <linux/prctl.h>
WATCHDOG_SECONDS = 0.5
CLOSE_SECONDS = 5.0


def die_with_parent(parent: int) -> None:
    """End this process when its parent (pid ``parent``) ends, however it ends: a ``kill -9``
    of the command runs none of its cleanup. On Linux the kernel sends SIGKILL at once
    (PR_SET_PDEATHSIG); a watchdog thread covers the rest (another OS, a parent that died
    before the call, or the death of the parent's thread that started this process rather
    than of the parent): it exits once this process has been handed to another parent."""
    if sys.platform.startswith("linux"):
        with contextlib.suppress(OSError, AttributeError):
            ctypes.CDLL(None, use_errno=True).prctl(PR_SET_PDEATHSIG, signal.SIGKILL)

    def watch() -> None:
        while os.getppid() == parent:
            time.sleep(WATCHDOG_SECONDS)
        os._exit(1)

    threading.Thread(target=watch, name="parent-watchdog", daemon=True).start()


def picklable(error: Exception) -> Exception:
    """``error`` itself when it survives pickling (a ConfigError, a CheckpointError: an
    executor raises the very error ``workers=0`` would), else a RuntimeError naming it."""
    try:
        pickle.loads(pickle.dumps(error))
    except Exception:
        return RuntimeError(f"{type(error).__name__}: {error}")
    return error


class EnvProcessError(RuntimeError):
    """An env process's env raised, or the process died; ``seed`` is the env seed of the
    episode it was running (None before its first reset)."""

    def __init__(self, message: str, seed: int | None) -> None:
        super().__init__(message)
        self.seed = seed


def serve(fd: int, parent: int) -> None:
    """An env process's loop: build the env it is sent, then run the calls it is sent
    (``(method, args, kwargs)``) until ``None`` or the end of the pipe."""
    die_with_parent(parent)
    conn = Connection(fd)
    env_id, env_kwargs = conn.recv()
    try:
        env = unrest.envs.make(env_id, **env_kwargs)
    except Exception as e:  # the evaluating process raises it, as it would its own
        conn.send(("setup", picklable(e)))
        return
    conn.send(("ready", (env.observation_space, env.action_space)))
    try:
        with contextlib.suppress(EOFError, OSError):  # the parent went away: nothing to answer
            while (call := conn.recv()) is not None:
                method, args, kwargs = call
                try:
                    conn.send(("ok", getattr(env, method)(*args, **kwargs)))
                except Exception as e:
                    conn.send(("error", f"{type(e).__name__}: {e}"))
    finally:
        env.close()


class EnvProcess(gym.Env):
    """One env in a process of its own, as a ``gym.Env`` (``reset``, ``step``, ``close`` and
    its spaces; not ``unwrapped``'s attributes: a policy that reads the env itself, an
    expert, runs beside an env in its own process). ``wait_ready`` before the first call."""

    def __init__(self, env_id: str, env_kwargs: dict[str, Any]) -> None:
        ours, theirs = socket.socketpair()
        code = (
            "from unrest.evaluation.env_processes import serve; "
            f"serve({theirs.fileno()}, {os.getpid()})"
        )
        # The parent's import path, as multiprocessing's spawn passes it: an env given as
        # "module:id" must import there as it does here.
        environment = {**os.environ, "PYTHONPATH": os.pathsep.join(p for p in sys.path if p)}
        self.process = subprocess.Popen(
            [sys.executable, "-c", code], pass_fds=[theirs.fileno()], env=environment
        )
        theirs.close()
        self.conn = Connection(ours.detach())
        self.conn.send((env_id, env_kwargs))
        self.seed: int | None = None

    def wait_ready(self) -> None:
        """Wait until the env is built; raise the error it met if it could not be."""
        kind, payload = self._receive()
        if kind == "setup":
            raise payload
        self.observation_space, self.action_space = payload

    def _died(self) -> EnvProcessError:
        with contextlib.suppress(subprocess.TimeoutExpired):
            self.process.wait(timeout=CLOSE_SECONDS)
        return EnvProcessError(
            f"env process died (exit code {self.process.poll()}, env seed {self.seed})", self.seed
        )

    def _send(self, method: str, *args: Any, **kwargs: Any) -> None:
        try:
            self.conn.send((method, args, kwargs))
        except OSError:
            raise self._died() from None

    def _receive(self) -> tuple[str, Any]:
        try:
            kind, payload = self.conn.recv()
        except (EOFError, OSError):
            raise self._died() from None
        if kind == "error":
            raise EnvProcessError(f"{payload} (env seed {self.seed})", self.seed)
        return kind, payload

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[Any, dict[str, Any]]:
        self.seed = seed
        self._send("reset", seed=seed, options=options)
        result: tuple[Any, dict[str, Any]] = self._receive()[1]
        return result

    def step_async(self, action: Any) -> None:
        self._send("step", action)

    def step_wait(self) -> tuple[Any, float, bool, bool, dict[str, Any]]:
        result: tuple[Any, float, bool, bool, dict[str, Any]] = self._receive()[1]
        return result

    def step(self, action: Any) -> tuple[Any, float, bool, bool, dict[str, Any]]:
        self.step_async(action)
        return self.step_wait()

    def close(self) -> None:
        with contextlib.suppress(OSError):
            self.conn.send(None)
        self.conn.close()
        try:
            self.process.wait(timeout=CLOSE_SECONDS)
        except subprocess.TimeoutExpired:  # a hung env: it would never read the None
            self.process.kill()
            self.process.wait()


def start_env_processes(env_id: str, n: int, env_kwargs: dict[str, Any]) -> list[gym.Env]:
    """``n`` env processes of ``env_id``, started together (each imports and builds its env
    at the same time as the others); all are closed if any cannot be built."""
    envs = [EnvProcess(env_id, env_kwargs) for _ in range(n)]
    try:
        for env in envs:
            env.wait_ready()
    except BaseException:
        for env in envs:
            env.close()
        raise
    return list(envs)
