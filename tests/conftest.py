"""Fixtures shared by every test package."""

import os
from pathlib import Path

import pytest


@pytest.fixture(scope="session")
def ray_cluster():
    """A Ray cluster of two nodes with one CPU each, on this machine, this process connected
    to it (the tests pass ``"auto"`` to join it). Started once, for the tests that ask."""
    ray = pytest.importorskip("ray", reason="the [ray] extra is not installed")
    from ray.cluster_utils import Cluster

    nodes = Cluster(initialize_head=True, head_node_args={"num_cpus": 1})
    nodes.add_node(num_cpus=1)
    # the workers import the tests' own hooks as pytest's process does: the repository on their path
    root = Path(__file__).resolve().parents[1]
    path = os.pathsep.join([str(root), os.environ.get("PYTHONPATH", "")]).rstrip(os.pathsep)
    ray.init(address=nodes.address, include_dashboard=False, log_to_driver=False,
             runtime_env={"env_vars": {"PYTHONPATH": path}})
    try:
        yield "auto"
    finally:
        ray.shutdown()
        nodes.shutdown()
