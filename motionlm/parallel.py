"""One ordered task runner for episodes, rollouts and collection: a local process pool or Ray.

    run = run_ordered(task, seeds, workers=2, backend="ray", init=build, init_args=(cfg,))
    run.results      # [task(state, seed) for seed in seeds], in item order
    run.restarts     # Ray workers that died and were replaced (their items re-ran)

`init(*init_args)` builds one worker's state once (a policy and an env); `task(state, item)`
runs one item in that worker. Results come back in item order whatever finishes first, so
the output does not depend on the backend or the worker count as long as an item's result
depends only on the item (every caller reseeds its env and policy per item).

Backends:
- "local": workers <= 1 runs in this process (init, then the items in order, then `close`);
  more workers are a 'spawn' ProcessPoolExecutor (no highway-env / torch state shared),
  so `task`, `init` and `init_args` must be picklable (module-level functions).
- "ray": one Ray actor per worker holds the state. `address` goes to `ray.init` ("auto": a
  running cluster; None: a local instance started here, and shut down at the end); an
  already initialised Ray is used as it is. A worker process that dies mid-run is replaced
  by a fresh actor and its unfinished items are submitted again (at most `retries` times
  per item), so nothing is lost or computed twice into the result; each replacement is
  logged and counted in `restarts`. An exception raised by `task` itself is not retried:
  it is re-raised in the driver.

Ray is imported only when backend == "ray" (it is the optional extra `motionlm[ray]`).
Test hook: MOTIONLM_TEST_EXIT_ON_ITEM=n with MOTIONLM_TEST_EXIT_MARKER=PATH makes the first
Ray worker to start its n-th item create PATH and exit hard (`os._exit(1)`), once per PATH.
"""

from __future__ import annotations

import logging
import os
import time
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass
from typing import Any

log = logging.getLogger(__name__)

BACKENDS = ("local", "ray")
RAY_EXTRA = "pip install motionlm[ray]"
EXIT_ON_ITEM_ENV = "MOTIONLM_TEST_EXIT_ON_ITEM"
EXIT_MARKER_ENV = "MOTIONLM_TEST_EXIT_MARKER"
IN_FLIGHT_PER_WORKER = 2  # items queued per Ray actor: the next one starts without a round trip


class ParallelError(RuntimeError):
    """Bad runner arguments, Ray missing, or an item that kept losing its worker."""


@dataclass
class RunStats:
    """What a run reports besides its results (filled in while it runs)."""

    backend: str = "local"
    workers: int = 1
    restarts: int = 0  # Ray worker processes that died and were replaced
    connect_s: float = 0.0  # ray.init (start or join the cluster); 0 for "local"


@dataclass(frozen=True)
class OrderedRun:
    """The results of `run_ordered`, in item order, and the run's stats."""

    results: list[Any]
    stats: RunStats

    @property
    def restarts(self) -> int:
        return self.stats.restarts


def check_backend(backend: str) -> str:
    """'local' or 'ray' (case-insensitive), else ParallelError listing them."""
    b = str(backend).strip().lower()
    if b not in BACKENDS:
        raise ParallelError(f"backend must be one of {', '.join(BACKENDS)}, got {backend!r}")
    return b


def import_ray() -> Any:
    """The ray module, or ParallelError naming the extra that installs it."""
    try:
        import ray
    except ImportError as e:
        raise ParallelError(f"backend 'ray' needs Ray, which is not installed: {RAY_EXTRA}") from e
    return ray


def run_ordered(
    task: Callable[[Any, Any], Any],
    items: Iterable[Any],
    workers: int = 1,
    backend: str = "local",
    init: Callable[..., Any] | None = None,
    init_args: Sequence[Any] = (),
    close: Callable[[Any], None] | None = None,
    address: str | None = None,
    retries: int = 3,
    progress: bool = False,
    desc: str = "items",
) -> OrderedRun:
    """[task(state, item) for item in items] on `workers` workers of `backend`, in item order.
    `close(state)` runs after the in-process run (workers <= 1, "local") finishes or fails."""
    stats = RunStats()
    results = list(
        iter_ordered(
            task, items, workers, backend, init, init_args, close, address, retries,
            progress, desc, stats,
        )
    )  # fmt: skip
    return OrderedRun(results, stats)


def iter_ordered(
    task: Callable[[Any, Any], Any],
    items: Iterable[Any],
    workers: int = 1,
    backend: str = "local",
    init: Callable[..., Any] | None = None,
    init_args: Sequence[Any] = (),
    close: Callable[[Any], None] | None = None,
    address: str | None = None,
    retries: int = 3,
    progress: bool = False,
    desc: str = "items",
    stats: RunStats | None = None,
) -> Iterator[Any]:
    """`run_ordered` as a generator: each result is yielded as soon as it and all results
    before it are done (a dataset writer can stream them). `stats` is filled in as it runs."""
    b = check_backend(backend)
    if int(workers) < 1:
        raise ParallelError(f"workers must be >= 1, got {workers}")
    if int(retries) < 0:
        raise ParallelError(f"retries must be >= 0, got {retries}")
    items = list(items)
    n = min(int(workers), max(1, len(items)))
    stats = stats if stats is not None else RunStats()
    stats.backend, stats.workers = b, n
    if not items:
        return
    bar = _bar(len(items), progress, desc)
    try:
        if b == "ray":
            gen = _ray_ordered(task, items, n, init, tuple(init_args), address, retries, stats)
        elif n == 1:
            gen = _inline(task, items, init, tuple(init_args), close)
        else:
            gen = _pool_ordered(task, items, n, init, tuple(init_args))
        for r in gen:
            yield r
            if bar is not None:
                bar.update(1)
    finally:
        if bar is not None:
            bar.close()


def _bar(total: int, on: bool, desc: str) -> Any:
    if not on:
        return None
    from tqdm import tqdm

    return tqdm(total=total, desc=desc, unit="it")


# ------------------------------------------------------------------------------ local


def _inline(
    task: Callable, items: list, init: Callable | None, init_args: tuple, close: Callable | None
) -> Iterator[Any]:
    state = init(*init_args) if init is not None else None
    try:
        for item in items:
            yield task(state, item)
    finally:
        if close is not None:
            close(state)


_STATE: dict[str, Any] = {}  # per pool process: the state `init` built


def _pool_init(init: Callable | None, init_args: tuple) -> None:
    _STATE["state"] = init(*init_args) if init is not None else None


def _pool_call(task: Callable, item: Any) -> Any:
    return task(_STATE["state"], item)


def _pool_ordered(
    task: Callable, items: list, n: int, init: Callable | None, init_args: tuple
) -> Iterator[Any]:
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor

    with ProcessPoolExecutor(
        max_workers=n,
        mp_context=mp.get_context("spawn"),
        initializer=_pool_init,
        initargs=(init, init_args),
    ) as pool:
        # map keeps the input order; every item is submitted up front.
        yield from pool.map(_pool_call, [task] * len(items), items)


# ------------------------------------------------------------------------------ ray


class _RayWorker:
    """A Ray actor's body: the state built once, then one item per call."""

    def __init__(self, setup: tuple[Callable | None, tuple]) -> None:
        init, init_args = setup
        self.state = init(*init_args) if init is not None else None
        self.count = 0

    def ready(self) -> int:
        return os.getpid()

    def run(self, task: Callable, item: Any) -> Any:
        self.count += 1
        _maybe_exit(self.count)
        return task(self.state, item)


def _maybe_exit(count: int) -> None:
    """The crash test hook (see the module docstring): fires once per marker path."""
    n = os.environ.get(EXIT_ON_ITEM_ENV)
    marker = os.environ.get(EXIT_MARKER_ENV)
    if not n or not marker or count != int(n):
        return
    try:
        fd = os.open(marker, os.O_CREAT | os.O_EXCL | os.O_WRONLY)
    except FileExistsError:
        return  # another worker already died for this marker
    os.write(fd, f"{os.getpid()}\n".encode())
    os.close(fd)
    os._exit(1)


def _ray_ordered(
    task: Callable,
    items: list,
    n: int,
    init: Callable | None,
    init_args: tuple,
    address: str | None,
    retries: int,
    stats: RunStats,
) -> Iterator[Any]:
    ray = import_ray()
    from ray.exceptions import RayActorError

    started_here = not ray.is_initialized()
    if started_here:
        t0 = time.perf_counter()
        ray.init(address=address, include_dashboard=False, log_to_driver=True)
        stats.connect_s = time.perf_counter() - t0
    Actor = ray.remote(num_cpus=1, max_restarts=0, max_task_retries=0)(_RayWorker)
    hook = {k: os.environ[k] for k in (EXIT_ON_ITEM_ENV, EXIT_MARKER_ENV) if k in os.environ}
    if hook:  # the crash test hook reaches the actors of an already running Ray too
        Actor = Actor.options(runtime_env={"env_vars": hook})
    # Ship the (possibly large) init arguments once through the object store.
    init_ref = ray.put((init, init_args))

    def spawn() -> Any:
        return Actor.remote(init_ref)

    actors = [spawn() for _ in range(n)]
    pending: dict[Any, tuple[int, int]] = {}  # object ref -> (item index, actor slot)
    load = [0] * n  # items in flight per actor slot
    attempts = [0] * len(items)
    todo = list(range(len(items)))[::-1]  # a stack: pop() gives the lowest index first
    done: dict[int, Any] = {}
    next_out = 0
    try:
        while next_out < len(items):
            for slot in range(n):
                while todo and load[slot] < IN_FLIGHT_PER_WORKER:
                    i = todo.pop()
                    pending[actors[slot].run.remote(task, items[i])] = (i, slot)
                    load[slot] += 1
            ready, _ = ray.wait(list(pending), num_returns=1)
            ref = ready[0]
            i, slot = pending.pop(ref)
            load[slot] -= 1
            try:
                done[i] = ray.get(ref)
            except RayActorError as e:
                attempts[i] += 1
                if attempts[i] > retries:
                    raise ParallelError(
                        f"item {i} ({items[i]!r}) lost its Ray worker {attempts[i]} times "
                        f"(retries={retries}): {e}"
                    ) from e
                lost = [i] + [j for r, (j, s) in list(pending.items()) if s == slot]
                for r in [r for r, (_, s) in pending.items() if s == slot]:
                    pending.pop(r)
                for j in lost[1:]:
                    attempts[j] += 1
                load[slot] = 0
                _kill(ray, actors[slot])
                actors[slot] = spawn()
                stats.restarts += 1
                log.warning(
                    "ray worker %d died with item %d in flight (%s); re-running its %d unfinished "
                    "item(s) on a fresh worker (restart %d)",
                    slot, i, type(e).__name__, len(lost), stats.restarts,
                )  # fmt: skip
                todo.extend(sorted(lost, reverse=True))
                todo.sort(reverse=True)
                continue
            while next_out in done:
                yield done.pop(next_out)
                next_out += 1
    finally:
        for a in actors:
            _kill(ray, a)
        if started_here:
            ray.shutdown()


def _kill(ray: Any, actor: Any) -> None:
    try:
        ray.kill(actor, no_restart=True)
    except Exception:  # already dead: nothing to release
        pass
