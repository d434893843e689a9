"""The device state of one prcl.Online (OpenCL, kernels/window.cl): the window of the last W
query columns in device memory, the arrival of a query, the sweeps over the active columns,
the divergence reset and the remap of a widened range. The database side is a
:class:`~prcl.online.dense_side.DenseSide` (S_db) or a
:class:`~prcl.online.descriptor_side.DescriptorSide` (X_db); the protocol is
prcl/online/online.py's docstring, the float64 reference prcl/reference/online.py."""
from __future__ import annotations

import math
from array import array

import numpy as np

from ..baselines import contrast
from ..errors import DivergenceError
from ..params import CLIP, DIVERGENCE_THRESHOLD, SEQSLAM_R, SLOPES_TENTHS, Params, Plan, backoff
from ..reference.online import online_line_offsets, shifted_line_offsets, start_shift_max
from . import ranges
from .dense_side import DenseSide
from .descriptor_side import DescriptorSide
from .kernels import Buffers, Launcher

KERNEL_FILE = "window.cl"
#: Leading zero floats of every row (>= the largest |row offset| of a sequence line, 12 for L = 11).
PAD_LEFT = 16
#: The default float vector width of the row kernels: CPU devices (PoCL, AVX-512), other devices.
CPU_VEC, OTHER_VEC = 16, 4
#: Vector widths the kernels are written for (window.h).
VECTOR_WIDTHS = (1, 2, 4, 8, 16)


def line_defines(L: int, causal: bool, lag: int, mean: bool, start_lines: str = "shift") -> dict:
    """-D constants of the sequence lines in kernels/window.cl (exact integer offsets), with
    the start-of-stream shift (prcl.reference.online.start_shift: at most SHIFTMAX queries,
    for the columns before SHIFT0)."""
    dcol, drow = online_line_offsets(L, causal, lag)
    shift0 = L - 1 - int(dcol[-1])
    shiftmax = start_shift_max(L, causal, lag, start_lines)
    _, drowx = shifted_line_offsets(np.arange(int(dcol[0]), int(dcol[-1]) + shiftmax + 1), 0)
    table = lambda a: "{" + ",".join(str(int(v)) for v in np.ravel(a)) + "}"   # noqa: E731
    return {"PRCL_SEQ_LEN": L, "PRCL_SEQ_SLOPES": len(SLOPES_TENTHS), "PRCL_SEQ_MEAN": int(mean),
            "PRCL_SEQ_DROW": table(drow), "PRCL_SEQ_DCOL": table(dcol),
            "PRCL_SEQ_SHIFT0": shift0, "PRCL_SEQ_SHIFTMAX": shiftmax,
            "PRCL_SEQ_XLEN": L + shiftmax, "PRCL_SEQ_DROWX": table(drowx)}


def row_stride(M: int, V: int) -> int:
    """Floats per stored row: PAD_LEFT + M + 2 V rounded up to 32 (128-byte rows), + 32 where
    that is a multiple of 256 (rows a multiple of 1 KB apart share L1 sets: 4K aliasing)."""
    ms = PAD_LEFT + -(-(M + 2 * V) // 32) * 32
    return ms + 32 if ms % 256 == 0 else ms


class Window:
    """Buffers, kernels and the per-arrival protocol of the OpenCL backend (one Online).
    Every kernel is built here; the buffers once M is known (here with S_db = D or X_db = X,
    else at the first arrival: allocate()). D: (S_db, lo, scale) of its normalisation;
    X: the L2-normalised X_db (float32); vector_width: PRCL_V (None: CPU_VEC on CPUs,
    OTHER_VEC elsewhere); gram, moments: X X^T's (min, max) and row sums where known (a
    prepared map)."""

    def __init__(self, h, params: Params, plan: Plan, D=None, X=None, vector_width=None,
                 gram=None, moments=None):
        self.h, self.params, self.plan = h, params, plan
        self.bufs = Buffers(h)
        self.side = None
        self.M = None
        self.w = params.w_seq if params.seq else 0.0
        self.backoffs = 0
        self.sweeps_done, self.sweeps_total, self.stopped = array("i"), array("i"), array("b")
        try:
            V = vector_width if vector_width is not None else (CPU_VEC if h.is_cpu else OTHER_VEC)
            self.V, self.W = V, plan.window
            # pa / pn rows: the active columns (all of the window during the warm-up) and squares
            self.Acap = max(plan.active, min(plan.warmup, plan.window))
            self.db_mode = 1 if D is not None else (0 if X is None else
                                                     (2 if params.method == "mul" else 3))
            base = {"PRCL_V": V, "PRCL_PADL": PAD_LEFT}
            if D is not None:
                # register blocking of the pass over D: at most 6 columns a work-item, the
                # active columns split evenly (8 active: 2 x 4, 2.7 ms a sweep less than 6 + 2 at
                # M = 2133, benchmarks/README-online.md)
                passes = -(-plan.active // 6)
                self.side = DenseSide(h, dict(base, PRCL_MIN=int(params.method == "min")),
                                      cols=min(-(-plan.active // passes), self.Acap))
            elif X is not None:
                self.side = DescriptorSide(h, X, params, base, self.Acap, plan.active, self.W,
                                           gram, moments)
            defines = dict(base, PRCL_MIN=int(params.method == "min"), PRCL_DB_MODE=self.db_mode,
                           PRCL_CLIP_LO=f"{CLIP[0]!r}f", PRCL_CLIP_HI=f"{CLIP[1]!r}f",
                           **line_defines(params.L, params.causal, plan.lag,
                                          params.seq_target == "mean", plan.start_lines))
            k = lambda name, **kw: Launcher.build(h, KERNEL_FILE, name, defines, **kw)   # noqa: E731
            self.k_sweep = k("prcl_online_sweep", want=16 if h.is_cpu else 64,
                             local_bytes_per_item=4)
            self.k_arrive = k("prcl_online_arrive")
            self.k_affine = k("prcl_online_affine")
            self.k_reset = k("prcl_online_reset")
            self.k_acc = k("prcl_online_acc_affine")
            if params.enhance == "contrast":
                # SPEC 7's z-score of one column: kernels/contrast.cl (prcl.baselines.contrast)
                self.k_z = Launcher(contrast._kernel(h, "prcl_zscore", "iiibb"),
                                    contrast.KERNEL_FILE)
            self._warm()
            if D is not None:
                self.allocate(D[0].shape[0], D)
            elif X is not None:
                self.allocate(X.shape[0], X=X)
        except BaseException:
            self.release()
            raise

    def launchers(self) -> list:
        """Every kernel this window launches (its database side's included)."""
        own = [self.k_sweep, self.k_arrive, self.k_affine, self.k_reset, self.k_acc]
        if self.params.enhance == "contrast":
            own.append(self.k_z)
        return own + (self.side.launchers() if self.side is not None else [])

    def _warm(self):
        """A launch of every kernel with its work-group size, doing nothing (Launcher.warm):
        the driver's first-launch compilation happens here, never in add()."""
        cl, h = self.h.cl, self.h
        dummy = cl.Buffer(h.context, cl.mem_flags.READ_WRITE, 4096)
        try:
            cl.enqueue_fill_buffer(h.queue, dummy, np.float32(0), 0, 4096)
            for k in self.launchers():
                k.warm(dummy)
            h.queue.finish()
        finally:
            dummy.release()

    # ---------------------------------------------------------------- buffers
    def allocate(self, M: int, D=None, X=None):
        """The device buffers for M database images (and the uploads of D or the descriptors)."""
        h, p, plan, V, W, Acap = self.h, self.params, self.plan, self.V, self.W, self.Acap
        cl = h.cl
        self.M = M
        self.Ms = Ms = row_stride(M, V)
        self.t = -1
        self.na = 0                 # active columns now
        self.nw = 0                 # window columns now
        self.s_rng, self.q_rng = ranges.s_range(plan), ranges.q_range(plan)
        self.q_sum, self.q_n = 0.0, 0
        self.n_out = 0
        self.raw_off = 0.0          # the offset of the stored raw values (set per arrival)
        self.qraw = np.zeros((W, W), dtype=np.float64)    # raw S_q among the window slots
        z = self.bufs.zeros
        self.ring_p = z(2 * W * Ms)
        self.ring_raw = z(2 * W * Ms)
        self.pa = [z(2 * Acap * Ms), z(2 * Acap * Ms)]
        self.cur = 0
        self.dbv = z(2 * Acap * Ms)
        self.snew = z(max(Ms, M + W + 16))    # + the similarities to the query ring
        self.qw = z(2 * Acap * W + Acap + 16)
        self.acc = z(2 * Ms)
        self.flags = self.bufs.keep(cl.Buffer(h.context, cl.mem_flags.READ_WRITE | cl.mem_flags.COPY_HOST_PTR,
                                              hostbuf=np.zeros(2, dtype=np.int32)))
        self.slot = 0
        self._flags_host = np.zeros(1, dtype=np.int32)
        adb = np.ones(Ms, dtype=np.float32)
        gdb = np.zeros(Ms, dtype=np.float32)
        self.c_ldb = self.c_edb = 0.0
        if D is not None:
            self.side.allocate(*D, M, Ms, PAD_LEFT, p, adb, gdb)
        elif X is not None:
            self.side.allocate(X, Ms, adb, gdb)
        if self.side is not None:
            self.c_ldb, self.c_edb = self.side.c_loop, self.side.c_excl
        self.adb = self.bufs.upload(adb)
        self.gdb = self.bufs.upload(gdb)
        if p.enhance == "contrast":
            self.zin = z(M + W + 16)
        h.queue.finish()

    def _read_row(self, buf, row) -> np.ndarray:
        out = np.empty(self.M, dtype=np.float32)
        self.h.cl.enqueue_copy(self.h.queue, out, buf, src_offset=4 * (row * self.Ms + PAD_LEFT))
        return out

    def _slot(self, col) -> int:
        return col % self.W

    def _norm(self) -> dict:
        """lo, scale, clip of S_hat for the kernels (lo in the units of the stored raw values:
        minus their offset)."""
        return {"lo": self.s_rng.lo - self.raw_off, "scale": self.s_rng.scale,
                "clip": int(self.plan.s_clip)}

    # ---------------------------------------------------------------- one arrival
    def add(self, s, s_q, x, use_q, off):
        """Query t: s (float64, M) with s_q, or the descriptor x (X_db mode); off: the run's
        offset of the raw similarities (float64), subtracted before they are stored in float32."""
        M, W, plan = self.M, self.W, self.plan
        self.t += 1
        t = self.t
        # 1. the new column's raw values (similarities, or their contrast enhancement)
        on_device = x is not None                   # X_db: s was computed in device memory
        if on_device:
            out = self.zin if self.params.enhance == "contrast" else self.snew
            s, s_q = self.side.similarities(x, t, out, self._slot)
            off = 0.0
        raw, values, on_device = self._raw(s, off, on_device)
        old_lo, old_scale = self.s_rng.lo, self.s_rng.scale
        changed = self.s_rng.update(values)
        if changed and old_lo is not None:
            self._rescale(old_lo, old_scale)
        # 2. S_q of the new column
        prev = min(t, W - 1)
        if use_q and t > 0:
            sq = np.asarray(s_q, dtype=np.float64)[len(s_q) - prev:]
            self.q_rng.update(sq)
            self.q_sum += float(sq.sum())
            self.q_n += sq.size
            u = self._slot(t)
            for k in range(prev):                   # column t - prev + k
                v = self._slot(t - prev + k)
                self.qraw[u, v] = self.qraw[v, u] = sq[k]
        # 3. window bookkeeping: who freezes, who leaves
        c0_old = max(0, t - W)                      # the window before this arrival: c0_old .. t-1
        c0 = max(0, t - W + 1)
        nw = t + 1 - c0
        na_old = self.na
        na = nw if t < plan.warmup else min(plan.active, nw)
        first_old_active = t - na_old               # old active columns: t - na_old .. t - 1
        n_leave = na_old - (na - 1)                 # old active columns that stop being active
        retire_first = int(n_leave > 0 and first_old_active < c0)
        retire_ring = -1
        if c0 > c0_old and not retire_first and t > 0:
            retire_ring = self._slot(c0_old)        # a frozen column leaves the window
        pa, pn = self.pa[self.cur], self.pa[1 - self.cur]
        if not on_device:
            self._write_snew(raw)
        self.k_arrive((M,), M=M, ms=self.Ms, W=W, n_leave=max(n_leave, 0),
                      slot0=self._slot(max(first_old_active, 0)), retire_first=retire_first,
                      retire_ring=retire_ring, use_acc=int(plan.q_far), na_old=na_old,
                      na_new=na, new_slot=self._slot(t), ring_p=self.ring_p,
                      ring_raw=self.ring_raw, pa=pa, pn=pn, acc=self.acc, snew=self.snew,
                      **self._norm())
        if retire_first or retire_ring >= 0:
            self.n_out += 1
        self.cur = 1 - self.cur
        self.na, self.nw = na, nw
        self.wbase = self._slot(c0)
        # 4. the query-side weights of this arrival
        self._q_weights(use_q)
        # 5. sweeps
        budget = self.params.max_iter if t < plan.warmup else plan.sweeps
        done = total = 0
        delta = math.inf
        while done < budget:
            delta = self._sweep()
            done += 1
            total += 1
            if not delta <= DIVERGENCE_THRESHOLD and self.w > 0:
                self.w = backoff(self.w)
                self.backoffs += 1
                self._reset()
                self._q_weights(use_q)
                done = 0
                continue
            if not math.isfinite(delta):
                raise DivergenceError(f"the online iterate became non-finite at query {t} with "
                                      f"w_seq = {self.w} and nothing left to back off")
            self.cur = 1 - self.cur             # commit
            if delta < self.params.tol:
                break
        self.sweeps_done.append(done)
        self.sweeps_total.append(total)
        self.stopped.append(int(delta < self.params.tol))
        if t >= plan.lag:
            return self._column(t - plan.lag)
        return None

    def _write_snew(self, raw):
        # not blocking: the host copy lives until the next arrival, and the flags read of the
        # first sweep (in-order queue) completes the transfer first
        self._snew_host = np.ascontiguousarray(raw, dtype=np.float32)
        self.h.cl.enqueue_copy(self.h.queue, self.snew, self._snew_host, is_blocking=False)

    def _raw(self, s, off, on_device):
        """The new column's raw values as stored (float64 on the host), the values in the
        units of the range, and whether they are in snew already: s - off, or the contrast
        enhancement -DD of s (SPEC 7, computed by kernels/contrast.cl's prcl_zscore from
        s - off on the M x 1 column in zin: with X_db the dots wrote s there; -DD does not
        depend on the offset). Sets raw_off, the offset of the stored values."""
        if self.params.enhance != "contrast":
            self.raw_off = off
            return s - off, s, on_device
        self.raw_off = 0.0
        h, cl, M = self.h, self.h.cl, self.M
        if not on_device:
            self._z_host = np.ascontiguousarray(s - off, dtype=np.float32)
            cl.enqueue_copy(h.queue, self.zin, self._z_host, is_blocking=False)
        self.k_z((1, M), M=M, N=1, hw=SEQSLAM_R // 2, X=self.zin, Z=self.snew)
        z = np.empty(M, dtype=np.float32)
        cl.enqueue_copy(h.queue, z, self.snew)
        z = z.astype(np.float64)
        return z, z, True

    def _rescale(self, old_lo, old_scale):
        """The range widened: map every stored iterate x to the new units."""
        lo, scale = self.s_rng.lo, self.s_rng.scale
        a = scale / old_scale
        b = (old_lo - lo) * scale
        M, ms = self.M, self.Ms
        self.k_affine((M,), M=M, ms=ms, buf=self.ring_p, row0=0, nrows=2 * self.W, ca=a, cb=b,
                      sq=0)
        self.k_affine((M,), M=M, ms=ms, buf=self.pa[self.cur], row0=0, nrows=self.na, ca=a,
                      cb=b, sq=self.na)
        if self.plan.q_far and self.n_out:
            self.k_acc((M,), M=M, ms=ms, acc=self.acc, ca=a, cb=b, n=self.n_out)

    def _q_weights(self, use_q):
        """qw = [c_lq Q (A x W) | c_eq (1 - Q) (A x W) | row sums of the first] for this arrival."""
        A, W, na, nw = self.Acap, self.W, self.na, self.nw
        w = np.zeros(2 * A * W + A + 16, dtype=np.float32)
        self.use_q_now = bool(use_q and nw > 1 and self.q_rng.lo is not None)
        self.use_far = False
        self.far = (0.0, 0.0, 0.0)
        if self.use_q_now:
            p, plan = self.params, self.plan
            # with the far field every seen query counts; without it the window's weight is fixed
            nq = max(self.t + 1, plan.q_count, 2) if plan.q_far else max(plan.q_count, 2)
            c_lq, c_eq = p.w_loop_q / (nq - 1), p.w_excl_q / (nq - 1)
            lo, sc = self.q_rng.lo, self.q_rng.scale
            slots = (np.arange(nw) + (self.t + 1 - nw)) % W
            q = (self.qraw[np.ix_(slots[nw - na:], slots)] - lo) * sc     # na x nw
            if plan.q_clip:                 # weights: Q and 1 - Q in [0, 1]
                np.clip(q, 0.0, 1.0, out=q)
            e = 1.0 - q
            own = (np.arange(na), np.arange(nw - na, nw))                 # each column itself
            q[own] = 0.0
            e[own] = 0.0
            ql = w[:A * W].reshape(A, W)
            qe = w[A * W:2 * A * W].reshape(A, W)
            ql[:na, :nw] = c_lq * q
            qe[:na, :nw] = c_eq * e
            w[2 * A * W:2 * A * W + na] = c_lq * q.sum(axis=1)
            if plan.q_far and self.n_out:
                qbar = (self.q_sum / self.q_n - lo) * sc if self.q_n else 0.0
                if plan.q_clip:
                    qbar = min(max(qbar, 0.0), 1.0)
                self.use_far = True
                self.far = (c_lq * qbar, c_lq * qbar * self.n_out,
                            c_eq * (1.0 - qbar) if p.method == "mul" else 0.0)
        self._qw_host = w                   # kept alive: the copy is not blocking
        self.h.cl.enqueue_copy(self.h.queue, self.qw, w, is_blocking=False)

    def _sweep(self) -> float:
        h, cl, M = self.h, self.h.cl, self.M
        pa, pn = self.pa[self.cur], self.pa[1 - self.cur]
        if self.side is not None:
            self.side.sums(pa, self.na, self.dbv)
        aux, aux0 = self.side.aux(self.na) if self.side is not None else (self.dbv, 0)
        scan = getattr(self.side, "scan", None)
        far = self.far
        self.k_sweep((-(-M // self.V), self.na), M=M, ms=self.Ms, W=self.W, capA=self.Acap,
                     nf=self.nw - self.na, na=self.na, wbase=self.wbase,
                     t0=self.t + 1 - self.nw, ring_p=self.ring_p,
                     ring_raw=self.ring_raw, pa=pa, pn=pn, **self._norm(), dbv=self.dbv,
                     aux=aux, aux0=aux0, adb=self.adb, gdb=self.gdb,
                     scan=scan if scan is not None else self.gdb, c_loop_db=self.c_ldb,
                     c_excl_db=self.c_edb, qw=self.qw, use_q=int(self.use_q_now), acc=self.acc,
                     use_far=int(self.use_far), far0=far[0], far1=far[1], far2=far[2],
                     w_seq=self.w, flags=self.flags, slot=self.slot,
                     scratch=cl.LocalMemory(4 * self.k_sweep.local))
        cl.enqueue_copy(h.queue, self._flags_host, self.flags, src_offset=4 * self.slot)
        self.slot = 1 - self.slot
        return float(self._flags_host.view(np.float32)[0])

    def _reset(self):
        """Divergence: every window column back to its S_hat (frozen ones in the ring too)."""
        self.k_reset((self.M,), M=self.M, ms=self.Ms, W=self.W, wbase=self.wbase,
                     nf=self.nw - self.na, na=self.na, ring_p=self.ring_p,
                     ring_raw=self.ring_raw, pa=self.pa[self.cur], **self._norm())

    def _column(self, col) -> np.ndarray:
        """A copy of the current iterate of window column col."""
        first_active = self.t + 1 - self.na
        if col >= first_active:
            return self._read_row(self.pa[self.cur], col - first_active)
        return self._read_row(self.ring_p, self._slot(col))

    def flush(self, k) -> list:
        return [self._column(self.t - k + 1 + i) for i in range(k)]

    def buffers(self) -> list:
        """Every device buffer of this window (its database side's included)."""
        return self.bufs.all + (self.side.bufs.all if self.side is not None else [])

    def release(self):
        if self.side is not None:
            self.side.release()
        self.bufs.release()
