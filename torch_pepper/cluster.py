"""Where a run goes besides this machine: the ``--cluster`` addresses of a Ray cluster
(:func:`check_cluster`) and the connection to one (:func:`connect`). The standard library
only until a connection is made, so the command line can check ``--cluster`` at once; the
pools that use it are :class:`~torch_pepper.pools.ray.RayPool` and
:class:`~torch_pepper.rollouts.nao.NaoRayPool`."""

from __future__ import annotations

__all__ = ["CLUSTER_HELP", "check_cluster", "connect"]

CLUSTER_HELP = ("ray (start Ray on this machine), auto (join the Ray cluster this machine is part of), or "
                "ray://HOST:PORT (join that cluster's client server)")


def check_cluster(cluster: str) -> str:
    """``cluster`` if it is ``"ray"``, ``"auto"`` or ``"ray://HOST:PORT"``, else a ValueError
    that lists the choices; and a ValueError naming the extra if Ray is not installed."""
    import importlib.util

    if not isinstance(cluster, str) or not (cluster in ("ray", "auto") or cluster.startswith("ray://")):
        raise ValueError(f"cluster must be {CLUSTER_HELP}; got {cluster!r}")
    if importlib.util.find_spec("ray") is None:
        raise ValueError("a Ray cluster needs the ray package: pip install 'torch-pepper[ray]'")
    return cluster


def connect(cluster: str) -> None:
    """Connect this process to ``cluster`` (see :func:`check_cluster`) unless it already is."""
    import ray

    check_cluster(cluster)
    if ray.is_initialized():
        return
    address = None if cluster == "ray" else cluster
    ray.init(address=address, include_dashboard=False, log_to_driver=False, configure_logging=False)
