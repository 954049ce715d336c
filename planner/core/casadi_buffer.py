"""Evaluating a CasADi Function on numpy arrays without DM conversions.

``f(numpy)`` converts every argument to a DM and ``.full()`` every result back: for a mapped
body-kinematics Function over 781 configurations that is 7 ms of conversions around 0.15 ms of
evaluation (measured here). :class:`Buffered` binds preallocated numpy buffers to a
``casadi.FunctionBuffer`` once and evaluates into them, with the same numbers (the same
evaluation, only the copies differ).
"""

from __future__ import annotations

import casadi as ca
import numpy as np


class Buffered:
    """``f`` (dense inputs and outputs) evaluated on numpy arrays: ``Buffered(f)(a, b, ...)`` returns
    a list of arrays shaped like ``f``'s outputs (``(n1, n2)``; fresh copies, safe to keep). An
    argument of ``(n1, m)`` for an input of ``(n1, k m)`` is repeated k times, as CasADi does for
    a mapped Function."""

    def __init__(self, f: ca.Function):
        for i in range(f.n_in()):
            if not f.sparsity_in(i).is_dense():
                raise ValueError(f"{f.name()}: input {i} is sparse; Buffered needs dense inputs")
        for i in range(f.n_out()):
            if not f.sparsity_out(i).is_dense():
                raise ValueError(f"{f.name()}: output {i} is sparse; Buffered needs dense outputs")
        self.f = f
        self._buffer, self._run = f.buffer()
        self._in = [np.zeros(f.nnz_in(i)) for i in range(f.n_in())]
        self._out = [np.zeros(f.nnz_out(i)) for i in range(f.n_out())]
        self._shape_out = [f.size_out(i) for i in range(f.n_out())]
        self._shape_in = [f.size_in(i) for i in range(f.n_in())]
        for i, a in enumerate(self._in):
            self._buffer.set_arg(i, memoryview(a))
        for i, r in enumerate(self._out):
            self._buffer.set_res(i, memoryview(r))

    def __call__(self, *args) -> list[np.ndarray]:
        if len(args) != len(self._in):
            raise ValueError(f"{self.f.name()} takes {len(self._in)} arguments, got {len(args)}")
        for buf, a, (n1, n2) in zip(self._in, args, self._shape_in, strict=True):
            a = np.asarray(a, dtype=np.float64)
            if a.size != buf.size:
                # As a mapped Function's call does: one block repeated across the map.
                a = a.reshape(n1, -1, order="F") if a.ndim < 2 else a
                if a.shape[0] != n1 or n2 % a.shape[1]:
                    raise ValueError(f"{self.f.name()}: an argument of shape {a.shape}, expected ({n1}, {n2})")
                a = np.tile(a, (1, n2 // a.shape[1]))
            buf[:] = a.ravel(order="F")
        self._run()
        if self._buffer.ret() != 0:
            raise RuntimeError(f"{self.f.name()}: evaluation failed (code {self._buffer.ret()})")
        return [r.reshape(shape, order="F").copy() for r, shape in zip(self._out, self._shape_out, strict=True)]


class Chunked:
    """``f`` mapped over any number of columns, in chunks of ``chunk`` calls of ``f`` (one
    :class:`Buffered` ``f.map(chunk)``, built once): ``Chunked(f, 256)(a, b, ...)`` with each
    argument either ``f``'s input shape (the same for every call) or n of them side by side
    (``(n1, n * n2)``); returns the outputs side by side, ``(m1, n * m2)``. A map per n cost
    10-17 ms to build and first call; certification asks for a new n on every plan."""

    def __init__(self, f: ca.Function, chunk: int = 256):
        self.f = f
        self.chunk = int(chunk)
        self._mapped = Buffered(f.map(self.chunk))
        self._cols_in = [f.size2_in(i) for i in range(f.n_in())]
        self._cols_out = [f.size2_out(i) for i in range(f.n_out())]

    def __call__(self, *args) -> list[np.ndarray]:
        args = [np.asarray(a, dtype=np.float64) for a in args]
        args = [a.reshape(self.f.size1_in(i), -1, order="F") for i, a in enumerate(args)]
        counts = {a.shape[1] // c for a, c in zip(args, self._cols_in, strict=True) if a.shape[1] != c}
        if len(counts) > 1:
            raise ValueError(f"{self.f.name()}: the mapped arguments disagree on the number of calls {sorted(counts)}")
        n = counts.pop() if counts else 1
        C = self.chunk
        outs: list[list[np.ndarray]] = [[] for _ in self._cols_out]
        for start in range(0, n, C):
            take = min(C, n - start)
            chunk_args = []
            for a, c in zip(args, self._cols_in, strict=True):
                if a.shape[1] == c:
                    chunk_args.append(a)  # the same for every call (repeated by Buffered)
                    continue
                part = a[:, start * c:(start + take) * c]
                if take < C:  # pad the last chunk with its last call
                    part = np.hstack([part, np.tile(part[:, -c:], (1, C - take))])
                chunk_args.append(part)
            for k, (o, c) in enumerate(zip(self._mapped(*chunk_args), self._cols_out, strict=True)):
                outs[k].append(o[:, : take * c])
        return [np.hstack(o) for o in outs]
