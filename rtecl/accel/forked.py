"""Run a function in a forked child process and take back its pickled result.

os.fork rather than multiprocessing: the child inherits the caller's arrays without copying or
pickling them, and it also works inside daemonic worker processes (multiprocessing's pool
workers, dask's), which multiprocessing refuses to give children. The child runs only the
function (numpy work), never the threads the parent may have (an OpenCL runtime's), and leaves
through os._exit, so no exit handler of the parent runs twice.
"""

from __future__ import annotations

import os
import pickle
import signal
import traceback


def available() -> bool:
    """Whether this platform can fork."""
    return hasattr(os, "fork")


class Forked:
    """``fn()`` running in a forked child; ``result()`` waits for its value (or raises its
    exception), ``cancel()`` kills it. Use as a context manager so that the child never
    outlives the caller's interest in it. Where no child can be forked (a process or memory
    limit), ``fn`` runs in the caller when ``result()`` is asked for: the same value, later."""

    def __init__(self, fn):
        self.pid = self._read = None
        self._fn = fn
        try:
            read, write = os.pipe()
        except OSError:
            return
        try:
            pid = os.fork()
        except OSError:
            os.close(read)
            os.close(write)
            return
        if pid == 0:  # the child: never returns into the caller's frames
            status = 1
            try:
                os.close(read)
                try:
                    payload = pickle.dumps((True, fn()), protocol=pickle.HIGHEST_PROTOCOL)
                except BaseException as e:  # noqa: BLE001 - every failure goes back to the parent
                    payload = pickle.dumps((False, _picklable(e)), protocol=pickle.HIGHEST_PROTOCOL)
                with os.fdopen(write, "wb") as out:
                    out.write(payload)
                status = 0
            finally:
                os._exit(status)
        os.close(write)
        self.pid, self._read, self._fn = pid, read, None

    def result(self):
        """The child's return value; its exception if it raised one."""
        if self._fn is not None:
            fn, self._fn = self._fn, None
            return fn()
        with os.fdopen(self._read, "rb") as f:
            payload = f.read()
        self._read = None
        _, status = os.waitpid(self.pid, 0)
        self.pid = None
        if not payload:
            raise RuntimeError(f"a forked build worker died without a result (wait status {status})")
        ok, value = pickle.loads(payload)
        if not ok:
            raise value
        return value

    def cancel(self) -> None:
        """Kill the child if it still runs, and reap it."""
        if self.pid is not None:
            os.kill(self.pid, signal.SIGKILL)
            os.waitpid(self.pid, 0)
            self.pid = None
        if self._read is not None:
            os.close(self._read)
            self._read = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.cancel()


def _picklable(e: BaseException) -> BaseException:
    """``e`` itself if it survives pickling, else a RuntimeError carrying its traceback."""
    try:
        pickle.loads(pickle.dumps(e))
        return e
    except Exception:  # noqa: BLE001
        text = "".join(traceback.format_exception(type(e), e, e.__traceback__))
        return RuntimeError(f"forked build worker failed:\n{text}")
