"""Where independent work runs: in this process, or on the workers of a Dask distributed cluster.

SIFT extraction (per image), matching and verification (per pair) and keypoint adjustment (per
sub-problem) are independent tasks. ``--scheduler ADDRESS`` sends them to a running Dask scheduler
(``dask scheduler`` on one machine, ``dask worker ADDRESS`` on each, colporf and pycolmap of this
machine's versions installed there); the default runs them here, with nothing to start. A task
carries its inputs (image bytes, keypoints, windows) and returns its outputs, so the workers need
no shared file system and never write the run's files: this process does, as results arrive.
Dask rather than Ray: its scheduler is a pure-Python wheel from the same registry, a worker is one
command, and ``LocalCluster`` runs the same code path on one machine for the tests.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator, Sequence
from typing import Any

from tqdm import tqdm

from . import ColporfError, __version__, logger

CONNECT_TIMEOUT_S = 20  # for the scheduler to answer and for its first worker to join


def _versions() -> tuple[str, str]:
    """colporf's and pycolmap's versions where this runs (on a worker: what it would compute with)."""
    import pycolmap

    return __version__, pycolmap.__version__


class Pool:
    """Runs ``fn(item, *shared)`` for many items: here (``address`` empty) or on the Dask cluster
    whose scheduler listens at ``address``. A context manager; the client closes at its end."""

    def __init__(self, address: str = "") -> None:
        self.address, self.client = address, None
        if not address:
            return
        try:
            from distributed import Client
        except ImportError:
            raise ColporfError("--scheduler needs Dask's distributed package: pip install 'colporf[cluster]'") from None
        try:
            self.client = Client(address, timeout=f"{CONNECT_TIMEOUT_S}s", set_as_default=False)
            self.client.wait_for_workers(1, timeout=CONNECT_TIMEOUT_S)
        except Exception as e:
            self.close()
            raise ColporfError(f"cannot use the Dask scheduler at {address}: {_reason(e)}") from None
        try:
            found = self.client.run(_versions)
        except Exception as e:
            self.close()
            raise ColporfError(f"the Dask workers at {address} cannot run colporf ({_reason(e)}): install colporf"
                               " on every worker") from None
        ours = _versions()
        odd = {w: v for w, v in found.items() if tuple(v) != ours}
        if odd:
            self.close()
            w, (c, p) = next(iter(odd.items()))
            raise ColporfError(f"Dask worker {w} has colporf {c} with pycolmap {p}, this machine colporf {ours[0]} with"
                               f" pycolmap {ours[1]}: install the same versions on every worker")
        logger.info("Dask: %d workers (%d threads) at %s", len(found), self.threads, address)

    @property
    def remote(self) -> bool:
        """Whether tasks run on a cluster (their inputs and outputs then cross the network)."""
        return self.client is not None

    @property
    def threads(self) -> int:
        """Tasks the cluster runs at once (1 here)."""
        if not self.remote:
            return 1
        return max(1, sum(w["nthreads"] for w in self.client.scheduler_info()["workers"].values()))

    def share(self, value: Any) -> Any:
        """``value`` as an argument every task reads (sent to each worker once, not with each task)."""
        return self.client.scatter(value, broadcast=True, hash=False) if self.remote else value

    def map(self, fn: Callable[..., Any], items: Sequence[Any], *shared: Any, load: Callable[[Any], Any] | None = None,
            desc: str = "", show_progress: bool = False, unit: str = "chunk") -> Iterator[tuple[int, Any]]:
        """``(index, fn(load(items[index]), *shared))`` for every item: in order here, in the order
        they end on a cluster. ``load`` (default: the item itself) reads a task's inputs just before it
        starts, so at most two tasks' inputs per worker thread are in memory. A task's exception is
        raised here."""
        load = load or (lambda item: item)
        bar = tqdm(total=len(items), desc=desc, unit=unit, disable=not show_progress, dynamic_ncols=True)
        try:
            if not self.remote:
                for i, item in enumerate(items):
                    yield i, fn(load(item), *shared)
                    bar.update()
                return
            from distributed import as_completed

            pending = iter(enumerate(items))
            index: dict[str, int] = {}

            def submit() -> Any:
                i, item = next(pending)
                data = self.client.scatter([load(item)], hash=False)[0]  # sent ahead, not inside the task graph
                future = self.client.submit(fn, data, *shared, pure=False)
                index[future.key] = i
                return future

            running = as_completed([submit() for _ in range(min(len(items), 2 * self.threads))], loop=self.client.loop)
            for future in running:
                result = future.result()
                if len(index) < len(items):
                    running.add(submit())
                yield index[future.key], result
                bar.update()
        finally:
            bar.close()

    def close(self) -> None:
        if self.client is not None:
            self.client.close()
            self.client = None

    def __enter__(self) -> Pool:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


HERE = Pool()  # the default: every task in this process


def _reason(e: BaseException) -> str:
    return str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
