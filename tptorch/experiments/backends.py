"""Where simulation episodes run: a local process pool (default) or Ray (one machine or a cluster).

Both backends run the same worker code (:mod:`tptorch.experiments.validate`'s ``_init_worker``
once per worker, then ``_episode`` per job); physics is deterministic, so for the same jobs both
give the same outcomes. Results come back in job order.

Ray (``pip install 'tptorch[ray]'``): without an address a local Ray is started in-process with
``workers`` CPUs; with ``address`` (e.g. ``ray://head:10001`` or ``auto``) the episodes run as Ray
actors on that cluster, whose nodes need this package, the skills directory and the scene file at
the same paths.
"""

from __future__ import annotations

from typing import Optional

__all__ = ["BACKENDS", "run_episodes"]

BACKENDS = ("pool", "ray")


def run_episodes(jobs: list, skills_dir: str, scene: Optional[str], *, backend: str = "pool", workers: int = 2,
                 address: Optional[str] = None, progress: bool = True, desc: str = "validation episodes") -> list:
    """Run every job (a dict of :func:`tptorch.experiments.validate._episode`) → results in job order."""
    if backend not in BACKENDS:
        raise ValueError(f"backend: expected one of {BACKENDS}, got {backend!r}")
    if address is not None and backend != "ray":
        raise ValueError(f"address: only used with backend='ray', got backend={backend!r}")
    workers = max(1, int(workers))
    if backend == "pool":
        return _pool(jobs, skills_dir, scene, workers, progress, desc)
    return _ray(jobs, skills_dir, scene, workers, address, progress, desc)


def _pool(jobs, skills_dir, scene, workers, progress, desc):
    import multiprocessing as mp
    import sys

    from tqdm import tqdm

    from .validate import _episode, _init_worker

    ctx = mp.get_context("fork" if sys.platform != "win32" else "spawn")
    with ctx.Pool(workers, initializer=_init_worker, initargs=(str(skills_dir), scene)) as pool:
        it = pool.imap(_episode, jobs)
        return list(tqdm(it, total=len(jobs), desc=desc, disable=not progress))


def _ray(jobs, skills_dir, scene, workers, address, progress, desc):
    try:
        import ray
        from ray.util import ActorPool
    except ImportError:
        raise ValueError("backend: 'ray' needs the ray package (pip install 'tptorch[ray]')") from None
    from tqdm import tqdm

    started = not ray.is_initialized()
    if started:
        if address is None:
            ray.init(num_cpus=workers, include_dashboard=False, log_to_driver=False,
                     configure_logging=False)
        else:
            ray.init(address=address, log_to_driver=False, configure_logging=False)

    @ray.remote(num_cpus=1)
    class _Worker:
        def __init__(self, skills_dir, scene):
            from .validate import _init_worker

            _init_worker(skills_dir, scene)

        def run(self, index, job):
            from .validate import _episode

            return index, _episode(job)

    try:
        actors = [_Worker.remote(str(skills_dir), scene) for _ in range(workers)]
        pool = ActorPool(actors)
        results = [None] * len(jobs)
        it = pool.map_unordered(lambda actor, item: actor.run.remote(*item), list(enumerate(jobs)))
        for index, result in tqdm(it, total=len(jobs), desc=desc, disable=not progress):
            results[index] = result
        for a in actors:
            ray.kill(a)
        return results
    finally:
        if started:
            ray.shutdown()
