"""One way to run independent tasks serially or on a Dask cluster (fleet, uncertainty, what-ifs).

:func:`map_tasks` calls ``fn(*args)`` for every argument tuple, in this process when
``workers == 0`` and no scheduler is given, else on Dask: a :class:`distributed.LocalCluster`
of ``workers`` single-threaded worker processes on 127.0.0.1 (settings in
:func:`_local_worker_config`), or the running scheduler at ``scheduler``. Results come back
in the order of the arguments, so a cluster run and a serial run are the same list when the
tasks are deterministic. An unreachable scheduler is one :class:`ClusterError` naming it.
"""

from __future__ import annotations

from spiralwatch_errors import SpiralwatchError


class ClusterError(SpiralwatchError, ValueError):
    """The Dask scheduler cannot be reached or the worker count is invalid (named)."""


def dask_client(scheduler: str | None, workers: int):
    """``(Client, label)``: on the scheduler at ``scheduler``, else on a new LocalCluster."""
    import dask
    from distributed import Client, LocalCluster

    if scheduler:
        try:
            return Client(scheduler, timeout="10s"), scheduler
        except (OSError, TimeoutError) as err:
            raise ClusterError(f"Dask scheduler {scheduler!r} is unreachable: {err}") from err
    with dask.config.set(_local_worker_config()):
        cluster = LocalCluster(n_workers=workers, threads_per_worker=1, processes=True, host="127.0.0.1",
                               dashboard_address=None, silence_logs=40)
    return Client(cluster), f"LocalCluster({workers})"


def check_scheduler(scheduler: str) -> None:
    """Connect to the scheduler at ``scheduler`` and close again: a command that will need it
    after a long computation fails at start instead (one :class:`ClusterError`)."""
    client, _ = dask_client(scheduler, 0)
    client.close()


def _local_worker_config() -> dict:
    """Dask settings of the LocalCluster's workers. Two Dask defaults made one worker 1.3 to
    1.5x slower than the serial loop on this CPU-bound work (bench_fleet.py, docs/fleet.md):
    ``MALLOC_TRIM_THRESHOLD_=65536`` in the workers' environment (glibc hands freed memory
    back to the system at once, so numpy's many temporary arrays fault their pages in
    again: about 1.2x), and the statistical profiler (a stack sample of the task thread
    every 10 ms: about 1.1x). Both are for long-lived shared clusters; here they are off."""
    import dask

    env = {k: v for k, v in (dask.config.get("distributed.nanny.pre-spawn-environ", {}) or {}).items()
           if k != "MALLOC_TRIM_THRESHOLD_"}
    return {"distributed.worker.profile.enabled": False, "distributed.nanny.pre-spawn-environ": env}


def map_tasks(fn, arg_tuples, *, scheduler: str | None = None, workers: int = 0, progress=None,
              name=None) -> tuple[list, str]:
    """``([fn(*a) for a in arg_tuples], cluster label)``, serially or on Dask.

    Parameters
    ----------
    fn : picklable callable (a module-level function)
    arg_tuples : sequence of tuples
    scheduler : address of a running Dask scheduler (``tcp://host:8786``), optional
    workers : worker processes of a LocalCluster; 0 with no scheduler runs serially
    progress : callable(done, total, label), optional; called as tasks finish
    name : callable(result) -> str, optional; the label given to ``progress``
    """
    args = [tuple(a) for a in arg_tuples]
    if not isinstance(workers, int) or isinstance(workers, bool) or workers < 0:
        raise ClusterError(f"workers={workers!r} must be a whole number >= 0")
    label = (lambda r: name(r) if name else "")
    if workers == 0 and not scheduler:
        out = []
        for i, a in enumerate(args, 1):
            out.append(fn(*a))
            if progress:
                progress(i, len(args), label(out[-1]))
        return out, "serial"
    if not args:
        return [], "none (no tasks)"
    from distributed import as_completed

    client, cluster = dask_client(scheduler, workers)
    try:
        futures = client.map(fn, *zip(*args), pure=False)
        index = {f.key: i for i, f in enumerate(futures)}
        out = [None] * len(args)
        for done, fut in enumerate(as_completed(futures), 1):
            out[index[fut.key]] = fut.result()
            if progress:
                progress(done, len(args), label(out[index[fut.key]]))
    finally:
        cluster_obj = getattr(client, "cluster", None)
        client.close()
        if cluster_obj is not None:
            cluster_obj.close()
    return out, cluster
