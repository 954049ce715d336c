"""Numeric CasADi calls without DM conversions (planner.core.casadi_buffer): the same numbers as
the Function's own call, for one call, a map with a repeated argument, and any count in chunks."""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest
from conftest import rng

from planner.core.casadi_buffer import Buffered, Chunked


@pytest.fixture(scope="module")
def fn():
    x = ca.SX.sym("x", 3)
    E = ca.SX.sym("E", 2, 2)
    return ca.Function("f", [x, E], [ca.vertcat(ca.sin(x[0]) * E[0, 1], x[1] * x[2] + E[1, 0]), ca.sumsqr(x)])


def test_buffered_equals_the_call(fn):
    x, E = rng(40).normal(size=3), rng(41).normal(size=(2, 2))
    got = Buffered(fn)(x, E)
    want = [np.asarray(a) for a in fn(x, E)]
    for g, w in zip(got, want, strict=True):
        assert g.shape == w.shape and np.array_equal(g, w)


def test_buffered_map_repeats_a_block_argument_like_casadi(fn):
    X, E = rng(42).normal(size=(3, 5)), rng(43).normal(size=(2, 2))
    m = fn.map(5)
    got = Buffered(m)(X, E)
    want = [np.asarray(a) for a in m(X, E)]
    assert all(np.array_equal(g, w) for g, w in zip(got, want, strict=True))
    with pytest.raises(ValueError):
        Buffered(m)(X, np.zeros((3, 2)))


@pytest.mark.parametrize("n", [1, 7, 8, 20])
def test_chunked_equals_one_map_for_any_count(fn, n):
    X, E = rng(44 + n).normal(size=(3, n)), rng(45).normal(size=(2, 2))
    got = Chunked(fn, 8)(X, E)
    want = [np.asarray(a) for a in fn.map(n)(X, E)]
    for g, w in zip(got, want, strict=True):
        assert g.shape == w.shape and np.array_equal(g, w)
