"""A Dask client for ``--scheduler``: ``local:K`` starts a local cluster of K single-threaded
worker processes (and stops it after), anything else is a scheduler address."""

from __future__ import annotations

import contextlib

from .errors import InputError


@contextlib.contextmanager
def dask_client(scheduler: str):
    """``with dask_client("local:2") as client:``; the client (and a local cluster) closed after."""
    try:
        from dask.distributed import Client, LocalCluster
    except ImportError:
        raise InputError("a Dask scheduler needs dask.distributed", 'pip install -e ".[cluster]"') from None
    if scheduler.startswith("local:"):
        cluster = LocalCluster(n_workers=int(scheduler.split(":")[1]), threads_per_worker=1, processes=True,
                               dashboard_address=None)
        client = Client(cluster)
    else:
        cluster, client = None, Client(scheduler)
    try:
        yield client
    finally:
        client.close()
        if cluster is not None:
            cluster.close()
