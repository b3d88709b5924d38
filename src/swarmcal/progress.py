"""Progress bars: tqdm when installed (the ``progress`` extra), a plain line on stderr otherwise;
and the one runner of independent jobs (an experiment's grid), in processes, with a bar."""

from __future__ import annotations

import os
import sys
from concurrent.futures import ProcessPoolExecutor
from typing import Callable, Iterable, Iterator, TypeVar

T = TypeVar("T")
R = TypeVar("R")


def progress(iterable: Iterable[T], total: int, desc: str, enabled: bool = True) -> Iterator[T]:
    """Iterate ``iterable`` showing a progress bar on stderr (nothing when ``enabled`` is false)."""
    if not enabled:
        yield from iterable
        return
    try:
        from tqdm import tqdm
    except ImportError:
        for k, item in enumerate(iterable):
            print(f"\r{desc}: {k + 1}/{total}", end="", file=sys.stderr, flush=True)
            yield item
        print(file=sys.stderr)
        return
    yield from tqdm(iterable, total=total, desc=desc, leave=False, dynamic_ncols=True)


def run_jobs(task: Callable[[T], R], jobs: list[T], processes: int = 1, desc: str = "runs",
             show: bool = True) -> list[R]:
    """``[task(job) for job in jobs]``, in ``processes`` worker processes when more than one (``task``
    must then be a module-level function), in order, with a progress bar. The worker processes share
    the cores: each runs its GBP on ``cores // processes`` threads unless ``$SWARMCAL_THREADS`` says."""
    if processes <= 1:
        return [task(j) for j in progress(jobs, len(jobs), desc, show)]
    from swarmcal.gbp.graph import default_threads

    threads = str(max(1, default_threads() // processes))
    with ProcessPoolExecutor(max_workers=processes, initializer=_share_cores, initargs=(threads,)) as pool:
        return list(progress(pool.map(task, jobs), len(jobs), desc, show))


def _share_cores(threads: str) -> None:
    """A worker process's initializer: its GBP threads (``$SWARMCAL_THREADS``) unless already set."""
    os.environ.setdefault("SWARMCAL_THREADS", threads)
