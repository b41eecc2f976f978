"""Launches and stops: how the host hands rays to a resident engine (``Engine``), runs it for a
number of cycles, and takes back what a launch wrote and why it stopped.

A launch stops early when nothing can happen until the host acts (``IDLE``), when a decision
needs the rays the shader is yet to store or the host still holds (``SHADE``), when the result
buffer is full, or on an overflow (raised by ``finish``). The rays the shader stores while the
input queue is full wait in the ring's further ``staging_records`` slots and, past those, in
order on the host (``submit``); the kernel stops, without advancing time, when it needs rays the
host still holds.
"""

from __future__ import annotations

import numpy as np
import pyopencl as cl

from rtecl import queues as Q
from rtecl.engine import records as R
from rtecl.engine.config import CPU_LAUNCH, GPU_LAUNCH
from rtecl.errors import InternalError, RteclError


class EngineStackOverflow(RteclError):
    """A thread needed more stack entries than the engine has (and spilling is off)."""


def default_launch_cycles(rt) -> int:
    """Cycles a launch simulates on ``rt``'s device where the configuration leaves it (0)."""
    return CPU_LAUNCH if rt.is_cpu else GPU_LAUNCH


class Launches:
    """The launch protocol of ``Engine`` (a base class of it): what the host may do between
    launches, and the launches themselves. It works on the engine's state (``state``, its
    copy of the kernel's EngineState), its kernel and buffers, and ``pending``, the rays the
    host holds for the input queue."""

    def prepare(self, id_count: int, parents: np.ndarray, first: np.ndarray, records: np.ndarray) -> None:
        """Hand the engine rays the shader has prepared ahead (QUEUE_RAY ``records``): the result
        of ray ``parents[i]`` makes the shader store ``records[first[i]:]``, as many as its spawn
        word says, and the engine stores them itself at that result's cycle (kernels/engine_io.h
        store_prepared), so the host need not shade before the engine goes on. Rays of ids below
        ``id_count`` that are not parents have none prepared. They replace what an earlier call
        prepared; not while a launch runs."""
        if self._in_flight is not None:
            raise InternalError("a launch is running: finish it first")
        rt, ctx, q = self.rt, self.rt.context, self.rt.queue
        rt.check_fits(len(records) * Q.QUEUE_RAY.itemsize + id_count * 4, "the rays prepared ahead")
        fresh = len(self.spawn_first) != id_count
        if fresh:
            self.spawn_first = np.full(id_count, R.LIST_END, np.uint32)
            self.d_spawn_first = cl.Buffer(ctx, cl.mem_flags.READ_ONLY, max(id_count, 1) * 4)
        self.spawn_first[parents] = first
        if len(records) > self._prepared_cap:
            self._prepared_cap = len(records)
            self.d_prepared = cl.Buffer(ctx, cl.mem_flags.READ_ONLY, len(records) * Q.QUEUE_RAY.itemsize)
        if len(records):
            cl.enqueue_copy(q, self.d_prepared, np.ascontiguousarray(records, Q.QUEUE_RAY))
        if fresh:
            cl.enqueue_copy(q, self.d_spawn_first, self.spawn_first)
        elif len(parents):
            # The ids a batch prepares lie in two runs (its pixels' primaries, then their AO
            # rays): upload the span on either side of the largest gap.
            ids = np.sort(parents)
            cut = int(np.argmax(np.diff(ids))) + 1 if len(ids) > 1 else len(ids)
            for run in (ids[:cut], ids[cut:]):
                if len(run):
                    lo, hi = int(run[0]), int(run[-1]) + 1
                    cl.enqueue_copy(q, self.d_spawn_first, self.spawn_first[lo:hi], dst_offset=lo * 4)
        q.finish()
        self.state[0]["prepared_ids"] = id_count
        self._set_buffers()

    @property
    def host_waiting(self) -> int:
        """Rays whose store waits on the host for room in the input queue's ring."""
        return sum(len(p) for p in self.pending)

    @property
    def queued(self) -> int:
        """Rays waiting in queues: the input queue, the stores waiting for it, the treelet queues."""
        s = self.state[0]
        return int(s["ring_tail"] - s["ring_head"]) + self.host_waiting + int(s["queued"])

    def room_for(self, rays: int) -> bool:
        """Whether ``rays`` more stores (rays > 0) would all find a slot in the input queue's
        ring after the stores waiting on the host: then the engine may store the next ones."""
        s = self.state[0]
        return rays > 0 and self.host_waiting + rays <= self.ring_slots - int(s["ring_tail"] - s["ring_head"])

    @property
    def launch_cycles(self) -> int:
        """Cycles a launch simulates at most: the configured ones, or by device (0)."""
        return self.config.launch_cycles or default_launch_cycles(self.rt)

    @property
    def shade_cause(self) -> R.ShadeCause | None:
        """What the last launch stopped for shading for (None: it did not)."""
        s = self.state[0]
        return R.ShadeCause(int(s["shade_cause"])) if int(s["stop"]) == R.EngineStop.SHADE else None

    def stops_for_stores(self, rays: int) -> bool:
        """Whether a launch started now would stop at once for ``rays`` stores the host owes and
        those it holds: under finite bandwidth, where the input queue has room for them
        (kernels/engine_queues.h host_store_due)."""
        s = self.state[0]
        return (self.books_stores and rays + self.host_waiting > 0
                and int(s["ring_tail"] - s["ring_head"]) < self.config.queue_capacity)

    def submit(self, records: np.ndarray) -> None:
        """Hand QUEUE_RAY records (their ``cycle``: when the shader stored them) to the input
        queue, in order."""
        if len(records):
            self.pending.append(np.ascontiguousarray(records, Q.QUEUE_RAY))

    def _push_pending(self) -> list[np.ndarray]:
        """Hand waiting rays to the ring's free slots (copies queued, not waited for); returns
        the arrays being copied, which must live until the queue has finished."""
        s = self.state[0]
        q = self.rt.queue
        sent = []
        while self.pending:
            free = self.ring_slots - int(s["ring_tail"] - s["ring_head"])
            if free == 0:
                break
            rec = self.pending.popleft()
            if len(rec) > free:
                self.pending.appendleft(rec[free:])
                rec = rec[:free]
            tail = int(s["ring_tail"]) % self.ring_slots
            first = min(len(rec), self.ring_slots - tail)  # the ring may wrap: up to two copies
            cl.enqueue_copy(q, self.d_ring, rec[:first], dst_offset=tail * Q.QUEUE_RAY.itemsize,
                            is_blocking=False)
            if first < len(rec):
                cl.enqueue_copy(q, self.d_ring, rec[first:], dst_offset=0, is_blocking=False)
            sent.append(rec)
            s["ring_tail"] = int(s["ring_tail"]) + len(rec)
        return sent

    def start(self, cycles: int) -> None:
        """Queue a launch of at most ``cycles`` cycles and return at once: the host may shade
        earlier results while it runs (``finish`` waits for it). Rays handed over with ``submit``
        after this reach the engine at the next launch.

        The launch stops early when nothing can happen until the host acts (``IDLE``), when a
        decision needs the rays the shader is yet to store or the host still holds (``SHADE``),
        when the result buffer is full, or on an overflow (raised by ``finish``). A pool too
        small for a pass grows. The rays the results spawn count as coming until ``shaded`` is
        called for them."""
        if self._in_flight is not None:
            raise InternalError("a launch is already running: finish it first")
        self.state[0]["res_count"] = 0
        self._in_flight = self._enqueue(self.now + cycles)

    def _enqueue(self, end: int):
        s = self.state[0]
        q = self.rt.queue
        sent = self._push_pending()
        s["host_waiting"] = self.host_waiting
        state_in = self.state.copy()
        cl.enqueue_copy(q, self.d_state, state_in, is_blocking=False)
        self.kernel.set_arg(self._end_arg, np.uint64(end))
        cl.enqueue_nd_range_kernel(q, self.kernel, (1,), (1,))
        state_out = np.empty_like(self.state)
        done = cl.enqueue_copy(q, state_out, self.d_state, is_blocking=False)
        q.flush()
        self.launches += 1
        return end, done, state_out, (sent, state_in)  # the host arrays must live until done

    def finish(self) -> tuple[np.ndarray, int]:
        """Wait for the launch ``start`` queued: its RESULT records and its EngineStop."""
        if self._in_flight is None:
            raise InternalError("no launch is running")
        while True:
            end, done, state_out, _keep = self._in_flight
            done.wait()
            self.state[:] = state_out
            self._in_flight = None
            if int(self.state[0]["stop"]) != R.EngineStop.POOL:
                break
            self.pool.grow(self.state[0])
            self._set_buffers()
            self._in_flight = self._enqueue(end)
        s = self.state[0]
        q = self.rt.queue
        n = int(s["res_count"])
        results = np.empty(n, Q.RESULT)
        if n:
            cl.enqueue_copy(q, results, self.d_results)
        stop = int(s["stop"])
        if stop == R.EngineStop.SHADE:
            self.shade_stops[self.shade_cause.name.lower()] += 1
        depth = int(self.image.header["max_depth"])
        if stop == R.EngineStop.RAY_STACK:
            raise EngineStackOverflow(
                f"ray {int(s['error_ray'])}: its own stack overflowed ({self.record_stack} entries; "
                f"the {self.image.layout.name} tree is {depth} levels deep)")
        if stop == R.EngineStop.OVERFLOW:
            raise EngineStackOverflow(
                f"ray {int(s['error_ray'])}: engine stack overflow ({self.config.stack_entries} "
                f"entries; the {self.image.layout.name} tree is {depth} levels deep); use "
                f"stack_spill to spill to memory")
        return results, stop

    def shaded(self, results: np.ndarray, owed: tuple[int, int] | None = None) -> None:
        """The shader has handled ``results`` and handed over (``submit``) every ray they
        spawn: those no longer count as coming (``owed``: their ``SpawnWord.owed``, if the
        caller has it). Not while a launch runs."""
        if self._in_flight is not None:
            raise InternalError("a launch is running: finish it first")
        exact, bound = Q.SpawnWord.owed(results) if owed is None else owed
        s = self.state[0]
        s["spawn_exact"] = int(s["spawn_exact"]) - exact
        s["spawn_bound"] = int(s["spawn_bound"]) - bound
