"""Shared pytest fixtures."""
from __future__ import annotations

import itertools
import os
import random

import pytest


@pytest.fixture(autouse=True)
def one_torch_thread():
    """CI runs the test workers in parallel on 2 cores: one torch thread each avoids oversubscription."""
    try:
        import torch
    except ImportError:  # pragma: no cover - torch is a core dependency
        yield
        return
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


_DOMAINS = itertools.count()


@pytest.fixture
def ros_context():
    """An rclpy context of its own, on a ROS domain of its own: the parallel test workers use
    disjoint ranges, and each test a new domain of its worker's range, so nothing a previous test's
    node still sends (a frame in flight while it shut down) reaches the next test."""
    rclpy = pytest.importorskip("rclpy")
    worker = os.environ.get("PYTEST_XDIST_WORKER", "gw0")[2:]
    index = int(worker) if worker.isdigit() else random.Random(os.getpid()).randrange(4)
    os.environ["ROS_DOMAIN_ID"] = str(1 + (index % 4) * 25 + next(_DOMAINS) % 25)  # 1-100: clear of ephemeral ports
    ctx = rclpy.context.Context()
    rclpy.init(context=ctx)
    yield ctx
    rclpy.shutdown(context=ctx)
