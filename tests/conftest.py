"""Shared fixtures: small seeded problems that train in seconds."""

from __future__ import annotations

import os

import numpy as np
import pytest
import torch

import nldpc


def pytest_configure(config):
    """Under pytest-xdist (``make test`` runs ``-n logical``) each worker process gets its share of
    the cores for torch's intra-op threads, so that the workers do not oversubscribe them (two
    workers of two threads each on two cores would contend for them). A serial run keeps torch's
    default; tests that need one thread ask for it (``one_thread``)."""
    workers = os.environ.get("PYTEST_XDIST_WORKER_COUNT")
    if workers:
        cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1
        torch.set_num_threads(max(1, cores // int(workers)))


DI_A = [[1.2, 1.0], [0.0, 1.0]]
DI_B = [[1.0], [0.5]]


def psd_exact(M) -> bool:
    """Is the exact symmetric matrix ``M`` (a list of rows of ``fractions.Fraction``) positive semidefinite?

    LDL' without pivoting in exact arithmetic: a negative pivot, or a zero pivot with a non-zero rest
    of its row, means it is not."""
    A = [row[:] for row in M]
    n = len(A)
    for k in range(n):
        p = A[k][k]
        if p < 0:
            return False
        if p == 0:
            if any(A[k][j] != 0 for j in range(k + 1, n)):
                return False
            continue
        for i in range(k + 1, n):
            f = A[i][k] / p
            for j in range(k + 1, n):
                A[i][j] -= f * A[k][j]
    return True


def tiny_config_dict(**sections) -> dict:
    """A double-integrator config small enough to train in well under a second."""
    base = {
        "name": "tiny",
        "seed": 3,
        "recipe": "fixed",  # these tests are about the machinery, not the default recipe
        "plant": {"type": "linear", "A": DI_A, "B": DI_B},
        "constraints": {"x_min": -10.0, "x_max": 10.0, "u_min": -1.0, "u_max": 1.0,
                        "terminal_min": -0.1, "terminal_max": 0.1},
        "objective": {"horizon": 3, "Q_x": 5.0, "Q_u": 0.5, "Q_V": 2.0, "Q_h": 10.0, "Q_g": 100.0,
                      "Q_terminal": 1.0, "terminal_cost": "dare"},
        "initial_states": {"distribution": "uniform", "low": -2.0, "high": 2.0,
                           "n_train": 64, "n_dev": 32, "n_test": 32},
        "policy": {"layers": 2, "width": 8, "saturation": "clamp", "zero_at_origin": True, "base": "lqr"},
        "lyapunov": {"layers": 2, "width": 8},
        "training": {"epochs": 5, "rollout": "closed_loop", "rollout_steps": 8, "checkpoint_every": 2},
        "evaluation": {"count": 40, "boxes": [2.0], "steps": 30},
    }
    for sec, values in sections.items():
        base[sec] = {**base.get(sec, {}), **values} if isinstance(values, dict) else values
    return base


def tiny_pendulum_dict(**sections) -> dict:
    """A torque-limited pendulum (``examples/pendulum.py``, a nonlinear plant file) small enough to
    train in seconds; ``sections`` update the base as in :func:`tiny_config_dict`."""
    base = {
        "name": "tiny_pendulum", "seed": 0, "recipe": "fixed",
        "plant": {"type": "python", "factory": "examples/pendulum.py:make_plant"},
        "constraints": {"x_min": -4.0, "x_max": 4.0, "u_min": -6.0, "u_max": 6.0},
        "objective": {"horizon": 3, "Q_x": 1.0, "Q_u": 0.05, "terminal_cost": "dare"},
        "initial_states": {"distribution": "uniform", "low": -0.5, "high": 0.5, "n_train": 64, "n_dev": 32,
                           "n_test": 8},
        "policy": {"layers": 1, "width": 8, "activation": "relu", "saturation": "clamp", "zero_at_origin": True,
                   "base": "lqr"},
        "lyapunov": {"type": "quadratic"},
        "training": {"epochs": 2, "lyapunov_epochs": 20},
        "evaluation": {"count": 20, "boxes": [1.0], "steps": 30},
    }
    for sec, values in sections.items():
        base[sec] = {**base.get(sec, {}), **values} if isinstance(values, dict) else values
    return base


@pytest.fixture
def one_thread():
    """One torch thread for the test: the verifier's small products gain nothing from more."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def train_one_thread(config: dict, run_dir):
    """``nldpc.train_run`` of a config dict with one torch thread (for module fixtures, which
    cannot take the function-scoped ``one_thread``); the thread count is restored after."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        return nldpc.train_run(nldpc.config_from_dict(config), run_dir, progress=False)
    finally:
        torch.set_num_threads(before)


@pytest.fixture
def tiny_config():
    return nldpc.config_from_dict(tiny_config_dict())


@pytest.fixture
def di_problem():
    torch.manual_seed(0)
    K, P = nldpc.lqr_gain(np.array(DI_A), np.array(DI_B), 5 * np.eye(2), 0.5 * np.eye(1))
    return nldpc.ControlProblem(
        plant=nldpc.LinearPlant(DI_A, DI_B), horizon=3, Q_x=5.0, Q_u=0.5,
        state_set=nldpc.Box.symmetric(10.0, 2), input_set=nldpc.Box.symmetric(1.0, 1),
        terminal_set=nldpc.Box.symmetric(0.1, 2),
        initial_states=nldpc.UniformStates(torch.full((2,), -2.0), torch.full((2,), 2.0)),
        Q_V=2.0, Q_h=10.0, Q_g=100.0, Q_terminal=1.0, terminal_cost=P,
    )
