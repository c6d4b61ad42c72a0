"""Ray for the trainer's tools: a local instance on loopback only, or a running cluster.

Ray reads its settings at import, so it is imported here, after they are set.
"""
from __future__ import annotations

import logging
import os


def start_ray(address: str | None = None, cpus: int | None = None):
    """Ray, connected: to the cluster at ``address``, or else to a new instance on this machine
    with ``cpus`` CPUs (default: all) whose every server listens on 127.0.0.1 only, with no
    dashboard and no usage reporting. One already connected in this process is kept."""
    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
    if address is None:
        # On Linux Ray advertises, and binds its servers to, the machine's outward address;
        # with cluster support off it takes the loopback one instead. Nothing leaves the machine.
        os.environ["RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"] = "0"
    import ray

    if ray.is_initialized():
        return ray
    local = {} if address else {
        "num_cpus": cpus,
        # Ray lowers its workers' priority (nice 15) to keep its own servers responsive; a run is
        # this machine's work, and at nice 15 anything else running (another training) starves it.
        "_system_config": {"worker_niceness": 0}}
    ray.init(address=address or "local", include_dashboard=False, log_to_driver=False, logging_level=logging.WARNING,
             **local)
    return ray
