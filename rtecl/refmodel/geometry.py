"""The geometry units of the reference model (docs/reference_rules.md, rules 18-23): a leaf's
triangle tests, and in a two-level image an instance's transform. ``GeometryModel`` is a mixin
of ``rtecl.refmodel.engine.ReferenceEngine``, which holds ``s`` (the structure), ``cfg``,
``geom_cycles``, the treelet state and the memory model."""

from __future__ import annotations

import numpy as np

from rtecl import queues as Q
from rtecl.engine.records import COST_SHARE, RayCost
from rtecl.refmodel.structures import far_to_hit, hit_better
from rtecl.refmodel.threads import DONE, GEOM, TRAV
from rtecl.refmodel.treelets import ACTIVE

NEG_INF32 = np.float32(-np.inf)


class GeometryModel:
    """A unit's geometry unit (a mixin: see the module)."""

    # ---------------------------------------------------------------- geometry (rules 18-23)

    def fetch_rows(self, unit, t, addrs, now, k):
        """Rule 19: 16 B requests of thread ``t`` through the L1 vertex cache, the pass's k-th
        on: (the cycle all are there, the pass's requests so far)."""
        mark = self.cost_mark(unit)
        ready = now
        for a in addrs:
            ready = max(ready, self.l1_request(unit, "vertex", a, now, k))
            k += 1
        unit.c["l1_vertex_bytes"] += 16 * len(addrs)
        self.share_fetch(unit, t, mark, RayCost.VERTEX_BYTES, 16 * len(addrs))
        return ready, k

    def geom_miss(self, unit, t, ready, now, k):
        """Rule 20: the lines are not all there when the last request is accepted."""
        if ready <= self.accepted(now, k - 1):
            return False
        t.fetched = t.memwait = True
        t.ready = ready
        unit.c["tc_geom_mem"] += ready - now
        return True

    def geom_done(self, unit, t, now, last, passes):
        """Rule 21: the thread's results are there a latency after the pass's last test."""
        unit.c["geom_passes"] += passes
        t.ready = last + self.cfg.geom_latency
        unit.c["tc_geom_pipe"] += t.ready - now

    def geom_pass(self, unit, t, now):
        """One geometry pass; the cycles it holds the unit."""
        unit.c["tc_geom_wait"] += now - t.ready
        if self.s.kind(t.ref) == "instance":
            return self.instance_pass(unit, t, now)
        return self.leaf_pass(unit, t, now)

    def leaf_pass(self, unit, t, now):
        """Rules 18-22: the whole leaf, its triangles' tests back to back."""
        s, cfg, c = self.s, self.cfg, unit.c
        first, count = s.leaf(t.ref)
        tris = range(first, first + count)
        k, last_accept = 0, now
        if not t.fetched:
            if s.indexed and not t.indexed:
                r, k = self.fetch_rows(unit, t, [s.index_addr(i) for i in tris], now, 0)
                t.indexed = True
                if self.geom_miss(unit, t, r, now, k):
                    t.fetched = False  # the vertices are still to be asked for
                    return self.port_cycles(k)
            r, k = self.fetch_rows(unit, t, [a for i in tris for a in s.vertex_addrs(i)], now, k)
            if self.geom_miss(unit, t, r, now, k):
                return self.port_cycles(k)
            last_accept = self.accepted(now, k - 1)
        t.fetched = t.memwait = t.indexed = False
        if cfg.geom_skip_masked:
            per = max(1, sum(cfg.geom_cycles_per_ray for q in range(4) if t.near[q] <= t.far[q]))
        else:
            per = self.geom_cycles
        if s.indexed:
            per += cfg.geom_index_cycles
        for i in tris:
            file_prim = s.prim(i)
            for q in range(4):
                if not (t.near[q] <= t.far[q]):
                    continue
                c["triangle_tests"] += 1
                self.ray_cost(t.id[q], RayCost.TRIANGLE_TESTS, COST_SHARE)
                base = s.instances[t.inst[q] - 1][2] if t.inst[q] else 0
                prim = base + file_prim
                tmax = t.tmax[q] if t.tmax[q] < t.best_t[q] else t.best_t[q]
                hit, th, hu, hv = s.triangle(t.pre[q], i, t.tmin[q], tmax)
                if hit and hit_better(th, prim, t.best_t[q], t.hit[q][1]):
                    t.hit[q] = (th, prim, hu, hv)
                    t.best_t[q] = th
                    t.far[q] = far_to_hit(t.far[q], th)
        self.geom_done(unit, t, now, max(now + (count - 1) * per, last_accept), count)
        all_done = True
        for q in range(4):
            done = bool(t.rflags[q] & Q.QUEUE_RAY_ANY_HIT) and t.hit[q][1] >= 0
            if done:
                t.best_t[q] = t.far[q] = NEG_INF32
            all_done &= t.lane_state[q] != ACTIVE or done
        t.state = DONE if all_done else TRAV
        t.pop = not all_done
        return max(count * per, self.port_cycles(k) if k else 0)

    def instance_pass(self, unit, t, now):
        """Rule 23 (two-level; with treelets rule 49)."""
        s = self.s
        addrs, root, base, index = s.instance(t.ref)
        k, last_accept = 0, now
        if not t.fetched:
            r, k = self.fetch_rows(unit, t, addrs, now, 0)
            if self.geom_miss(unit, t, r, now, k):
                return self.port_cycles(k)
            last_accept = self.accepted(now, k - 1)
        t.fetched = t.memwait = False
        spilled = now
        if self.treelets:  # rule 49: the rays enter the bottom tree through its treelet's queue
            if self.defer:
                self.defer_entry(unit, t, root, list(t.near), list(t.far), [index + 1] * 4)
            else:
                near, far = list(t.near), list(t.far)
                self.stop_lanes(unit, t, root, near, far, now, index + 1)
                t.near, t.far = near, far
            t.pop, t.state = True, TRAV
        else:
            sp = len(t.stack)
            self.push(unit, t, s.exit_entry())
            spilled = self.spill(unit, t, sp, sp + 1, False, now) if sp >= self.cfg.stack_entries else now
            t.pre = [s.prepare(s.instance_ray(index, r)) for r in t.ray]
            t.inst = [index + 1] * 4
            t.ref = root
            t.state = TRAV if self.fetched(root) else GEOM
        unit.c["instance_passes"] += 1
        self.geom_done(unit, t, now, last_accept, 1)
        t.ready = max(t.ready, spilled)
        return max(self.geom_cycles, self.port_cycles(k) if k else 0)
