"""Per-scene work in parallel: in this process, in worker processes on this machine, or as
tasks on a Ray cluster (the `ray` extra). Each scene is an independent call that writes
its own result atomically, so a failed scene or worker loses nothing else: the others
finish, the failures are reported together, and a rerun does only what is missing.

With several workers each gets one core (one onnxruntime and one rayon thread), since
scenes, not threads, are the parallel unit.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from multiprocessing import get_context
from typing import Any

SINGLE_THREADED = {"RAYON_NUM_THREADS": "1", "OMP_NUM_THREADS": "1"}


class SceneFailures(RuntimeError):
    """Some scenes failed; the others' results are written."""

    def __init__(self, failures: list[tuple[str, str]], total: int):
        self.failures = failures
        shown = "; ".join(f"{name}: {why}" for name, why in failures[:5])
        more = f" (and {len(failures) - 5} more)" if len(failures) > 5 else ""
        super().__init__(
            f"{len(failures)} of {total} scene(s) failed: {shown}{more}. The others are saved; rerun to retry these."
        )


def _single_threaded() -> None:
    os.environ.update(SINGLE_THREADED)


def _guarded(fn: Callable[..., str], name: str, args: tuple) -> tuple[str, str | None, str | None]:
    """(name, message, error): runs in the worker, so that one scene's error is data."""
    try:
        return name, fn(*args), None
    except Exception as e:  # noqa: BLE001 (reported with the scene's name, the run goes on)
        return name, None, f"{type(e).__name__}: {e}"


def run_scenes(
    fn: Callable[..., str],
    scenes: Sequence[tuple[str, tuple]],
    jobs: int = 1,
    ray_address: str | None = None,
) -> Iterator[str]:
    """Calls `fn(*args)` for each (name, args) of `scenes` and yields the messages it
    returns, in the order the scenes finish. `fn` must be a module-level function (it is
    sent to other processes by reference). `ray_address`: "local" starts a Ray instance
    with `jobs` CPUs here, anything else is passed to `ray.init` (e.g. "auto",
    "ray://head:10001"). Raises SceneFailures at the end if any scene failed."""
    failures: list[tuple[str, str]] = []
    if ray_address is not None:
        results: Iterator[tuple[str, str | None, str | None]] = _on_ray(fn, scenes, jobs, ray_address)
    elif jobs <= 1:
        results = (_guarded(fn, name, args) for name, args in scenes)
    else:
        results = _in_processes(fn, scenes, jobs)
    for name, message, error in results:
        if error is not None:
            failures.append((name, error))
            yield f"{name}: FAILED ({error})"
        else:
            yield message if message is not None else name
    if failures:
        raise SceneFailures(failures, len(scenes))


def _in_processes(fn: Callable[..., str], scenes: Sequence[tuple[str, tuple]], jobs: int) -> Iterator[Any]:
    ctx = get_context("spawn")
    with ProcessPoolExecutor(jobs, mp_context=ctx, initializer=_single_threaded) as pool:
        pending = {pool.submit(_guarded, fn, name, args) for name, args in scenes}
        while pending:
            done, pending = wait(pending, return_when=FIRST_COMPLETED)
            for future in done:
                yield future.result()


def _on_ray(fn: Callable[..., str], scenes: Sequence[tuple[str, tuple]], jobs: int, address: str) -> Iterator[Any]:
    try:
        import ray
    except ImportError as e:
        raise RuntimeError("--ray needs Ray: install the ray extra, pip install 'semlaps[ray]'") from e
    started = not ray.is_initialized()
    if started:
        options: dict[str, Any] = {"runtime_env": {"env_vars": SINGLE_THREADED}, "log_to_driver": False}
        if address == "local":
            options |= {"num_cpus": max(jobs, 1), "include_dashboard": False}
        else:
            options["address"] = address
        ray.init(**options)
    try:
        # A task whose worker dies is retried by Ray; one that raises is reported, not retried.
        task = ray.remote(num_cpus=1, max_retries=2)(_guarded)
        pending = [task.remote(fn, name, args) for name, args in scenes]
        while pending:
            done, pending = ray.wait(pending, num_returns=1)
            yield ray.get(done[0])
    finally:
        if started:
            ray.shutdown()
