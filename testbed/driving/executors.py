"""A Dask ``distributed`` cluster as the executor of a campaign's runs.

The campaign runner is written against ``concurrent.futures.Executor`` (its default is a local process
pool, ``testbed.driving.campaign.process_pool``); ``dask_executor`` hands the same runs to a Dask cluster
(``"local"`` starts a ``LocalCluster`` on loopback).
"""

from __future__ import annotations

import concurrent.futures
import contextlib
from collections.abc import Iterator

from distributed import Client, LocalCluster

from testbed.errors import ConfigError


@contextlib.contextmanager
def dask_executor(scheduler: str, workers: int) -> Iterator[concurrent.futures.Executor]:
    """An executor on the Dask cluster at ``scheduler`` (``tcp://HOST:PORT``), or, for ``"local"``, on a
    ``LocalCluster`` of ``workers`` single-threaded worker processes on loopback, closed on exit.

    Raises:
        ConfigError: the scheduler cannot be reached.
    """
    if scheduler == "local":
        with (
            LocalCluster(
                n_workers=workers, threads_per_worker=1, processes=True, host="127.0.0.1", dashboard_address=None
            ) as cluster,
            Client(cluster) as client,
        ):
            yield client.get_executor()
        return
    try:
        client = Client(scheduler, timeout=10)
    except (OSError, TimeoutError, ValueError) as error:
        raise ConfigError(f"--scheduler {scheduler!r}: cannot connect ({error})") from None
    with client:
        yield client.get_executor()
