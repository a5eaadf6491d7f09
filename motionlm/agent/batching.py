"""Lockstep episodes: E closed-loop episodes in one process, their replans batched.

    batcher = PlanBatcher(len(policies))
    for slot, p in enumerate(policies):
        p.attach_batcher(batcher, slot)           # ModelPolicy: plans go through the batcher
    results = run_lockstep([functools.partial(run_one, p, s) for p, s in ...], batcher)

Every episode keeps its own logic and runs in its own thread. When a model policy replans it
hands its window to the batcher and waits; once every live episode is waiting for a plan (or
has finished), the last one to arrive makes ONE model call per planner and window shape for
all waiting windows and hands each episode its slice. Episodes that finish leave the batch;
an exception in one episode aborts the others (they raise `BatchAborted` at their next plan)
and `run_lockstep` re-raises the first real error, so nothing waits forever.

Identical results to sequential episodes: each episode samples from its own generator (the
one `ModelPolicy.reset` seeds), and the planner draws scene b's noise from generator b with
the shapes of a batch-of-one call (`MotionLM.sample` / `ExportedModel.sample` with one
generator per scene). The model's float outputs for a row do not depend on the batch size on
CPU (checked bitwise in tests/test_batched.py) once a scene has >= 4 rows in every matrix
product (`rows_exact`; smaller models plan window by window), so the tokens, and everything
downstream of them, are the same. Windows of different shapes (map points per polyline) are never padded
into one call: they go into separate calls.

Threads, not processes: the point is fewer, bigger model calls, and one thread per episode
keeps every episode's code as it is. The threads take turns (a baton lock, `PlanBatcher.turn`):
exactly one episode runs Python at a time, until it waits for its plan or ends, and the
others are blocked on the baton, not on the GIL. Without the baton, 8 episodes competing for
the GIL made the simulator and window code 2.6x slower (every small torch op releases the
GIL and then waits up to the 5 ms switch interval to get it back), more than the batching
saved.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol, TypeVar

import numpy as np

T = TypeVar("T")
Plan = tuple[np.ndarray, np.ndarray]  # xy (R, A, T, 2) window frame, tokens (R, A, T)


class BatchAborted(RuntimeError):
    """Another episode of the same lockstep batch failed; this one stops at its next plan."""


class BatchPlanner(Protocol):
    """Plans B one-window batches in one model call, one generator per window."""

    def generator(self, seed: int) -> Any: ...

    def plan(
        self, batches: Sequence[Mapping[str, np.ndarray]], generators: Sequence[Any]
    ) -> list[Plan]: ...


@dataclass
class _Request:
    slot: int
    planner: Any
    batch: Mapping[str, np.ndarray]
    generator: Any
    result: Plan | None = None
    error: BaseException | None = None
    done: bool = False


@dataclass
class BatchStats:
    """What a batcher did: model calls, windows planned, seconds inside the calls."""

    calls: int = 0
    windows: int = 0
    seconds: float = 0.0
    sizes: list[int] = field(default_factory=list)  # windows per call


class PlanBatcher:
    """The rendezvous of `members` episodes' plan requests (see the module docstring)."""

    def __init__(self, members: int) -> None:
        if members < 1:
            raise ValueError(f"PlanBatcher: members must be >= 1, got {members}")
        self._cv = threading.Condition()
        self.turn = threading.Lock()  # the baton: held by the one episode running Python
        self._live = int(members)
        self._pending: list[_Request] = []
        self._error: BaseException | None = None
        self.stats = BatchStats()

    def plan(
        self, slot: int, planner: Any, batch: Mapping[str, np.ndarray], generator: Any
    ) -> Plan:
        """Episode `slot`'s plan of one window; blocks until the batch it joins is planned.

        The caller holds the baton (`turn`); while it waits for the others it hands the baton
        on, and it holds it again when this returns or raises."""
        req = _Request(int(slot), planner, batch, generator)
        handed_on = False
        try:
            with self._cv:
                self._raise_if_aborted()
                self._pending.append(req)
                while not req.done:
                    if self._error is not None:
                        self._pending = [r for r in self._pending if r is not req]
                        self._raise_if_aborted()
                    if len(self._pending) >= self._live:
                        self._flush()  # every live episode waits: plan them all (lock held)
                    else:
                        if not handed_on:
                            self.turn.release()  # the next episode runs until its plan
                            handed_on = True
                        self._cv.wait()
        finally:
            if handed_on:
                self.turn.acquire()
        if req.error is not None:
            raise req.error
        assert req.result is not None
        return req.result

    def leave(self) -> None:
        """An episode finished (or failed): the others no longer wait for it."""
        with self._cv:
            self._live -= 1
            self._cv.notify_all()

    def abort(self, error: BaseException) -> None:
        """Stop the batch: waiting and later plan calls raise BatchAborted."""
        with self._cv:
            if self._error is None:
                self._error = error
            self._cv.notify_all()

    def _raise_if_aborted(self) -> None:
        if self._error is not None:
            raise BatchAborted(
                f"another episode of the batch failed: {type(self._error).__name__}: {self._error}"
            )

    def _flush(self) -> None:
        """Plan every pending request: one call per (planner, window shapes) group, in slot
        order. A failing call fails its requests (their episodes raise it)."""
        pending = sorted(self._pending, key=lambda r: r.slot)
        self._pending = []
        groups: dict[tuple, list[_Request]] = {}
        for r in pending:
            shapes = tuple((k, np.shape(v)) for k, v in sorted(r.batch.items()))
            groups.setdefault((id(r.planner), shapes), []).append(r)
        for reqs in groups.values():
            t0 = time.perf_counter()
            try:
                plans = reqs[0].planner.plan([r.batch for r in reqs], [r.generator for r in reqs])
                if len(plans) != len(reqs):
                    raise RuntimeError(f"planner returned {len(plans)} plans for {len(reqs)}")
                for r, p in zip(reqs, plans):
                    r.result = p
            except BaseException as e:
                for r in reqs:
                    r.error = e
            self.stats.seconds += time.perf_counter() - t0
            self.stats.calls += 1
            self.stats.windows += len(reqs)
            self.stats.sizes.append(len(reqs))
            for r in reqs:
                r.done = True
        self._cv.notify_all()


# Rows per scene from which a CPU matrix product gives a row the same bits whatever the batch
# size. Measured (torch CPU, one thread): nn.Linear outputs of a row differ in the last bits
# between a batch of one and larger batches only when the batch of one has 1-3 rows (a
# small-M kernel); from 4 rows on they are bitwise equal. A scene's smallest products have
# A rows (the encoder's modeled-agent path) and R * A (the decoder), so models with A < 4
# modeled agents plan each window in its own call (exact, not batched).
EXACT_MIN_ROWS = 4


def rows_exact(num_modeled: int, num_rollouts: int) -> bool:
    """Whether windows of this model can share one call and keep their sequential bits."""
    return min(int(num_modeled), int(num_modeled) * int(num_rollouts)) >= EXACT_MIN_ROWS


def concat_batches(batches: Sequence[Mapping[str, np.ndarray]]) -> dict[str, np.ndarray]:
    """One-window `stack_windows` dicts of equal shapes -> one (B, ...) dict (B = len)."""
    if len(batches) == 1:
        return dict(batches[0])
    return {k: np.concatenate([np.asarray(b[k]) for b in batches]) for k in batches[0]}


def run_lockstep(tasks: Sequence[Callable[[], T]], batcher: PlanBatcher | None) -> list[T]:
    """Run the tasks (one episode each) in lockstep threads; results in task order.

    One task runs in the calling thread, as a sequential episode would. The first exception
    of a task (not a BatchAborted of the others) is re-raised after every thread ended."""
    if batcher is None:
        batcher = PlanBatcher(max(1, len(tasks)))
    if len(tasks) == 1:
        batcher.turn.acquire()
        try:
            return [tasks[0]()]
        finally:
            batcher.leave()
            batcher.turn.release()
    results: list[Any] = [None] * len(tasks)
    errors: list[BaseException | None] = [None] * len(tasks)

    def work(i: int) -> None:
        batcher.turn.acquire()  # run only while holding the baton (module docstring)
        try:
            results[i] = tasks[i]()
        except BaseException as e:
            errors[i] = e
            batcher.abort(e)
        finally:
            batcher.leave()
            batcher.turn.release()

    threads = [
        threading.Thread(target=work, args=(i,), name=f"lockstep-{i}", daemon=True)
        for i in range(len(tasks))
    ]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    real = [e for e in errors if e is not None and not isinstance(e, BatchAborted)]
    if real or any(e is not None for e in errors):
        raise (real or [e for e in errors if e is not None])[0]
    return results


def replicas(factory: Callable[[], Any], n: int) -> list[Any]:
    """n policies for n lockstep episodes: `factory()` once, then `policy.replica()` (shares
    the loaded model and its planner) where the policy has one, else `factory()` again."""
    first = factory()
    out = [first]
    for _ in range(int(n) - 1):
        rep = getattr(first, "replica", None)
        out.append(rep() if rep is not None else factory())
    return out


def attach(policies: Sequence[Any], batcher: PlanBatcher) -> None:
    """Route the policies' model plans through `batcher` (policies without a model: no-op)."""
    for slot, p in enumerate(policies):
        fn = getattr(p, "attach_batcher", None)
        if fn is not None:
            fn(batcher, slot)
