"""The local cluster's own process: ``python -m sim.campaign.localcluster WORKERS``.

``sim.campaign`` starts it in a session of its own, so a terminal's Ctrl-C (sent to the
foreground process group) reaches the command only, at any moment, and never the scheduler
or a worker: the command handles it and closes this process's standard input. This process
starts a ``distributed.LocalCluster`` of WORKERS single-threaded worker processes, writes its
scheduler's address as one line to standard output, and closes the cluster when its standard
input ends: when the command closes it, exits or is killed.
"""

from __future__ import annotations

import logging
import sys

from .engine import CONFIG, quiet


def main(argv: list[str]) -> int:
    """Run a cluster of ``argv[0]`` workers until standard input ends; exit status 0."""
    import dask
    from distributed import LocalCluster

    quiet()
    with dask.config.set(CONFIG):
        # no dashboard; the scheduler's health routes on a free loopback port (its default,
        # 8787, is another campaign's when two run at once)
        # preload: each worker imports the task's module (numpy, CasADi, the simulator: over
        # a second) as it starts, while the command compiles the controllers, not when the
        # first batch arrives
        local = LocalCluster(n_workers=int(argv[0]), threads_per_worker=1, processes=True,
                             preload=["sim.campaign.worker"],
                             silence_logs=logging.ERROR, dashboard_address=None,
                             scheduler_kwargs={"dashboard_address": "127.0.0.1:0"})
        try:
            try:
                print(local.scheduler_address, flush=True)
            except BrokenPipeError:  # the command is gone already
                return 0
            sys.stdin.read()
        finally:
            local.close(timeout=10)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
