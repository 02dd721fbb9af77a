"""Running refit's tasks on a Dask distributed cluster, with bounded waits.

Connecting: a malformed scheduler address fails at once; an unreachable one
after :data:`CONNECT_TIMEOUT_S` (no client is left behind either way). Running:
a task whose worker died is rerun by the scheduler (twice); when the cluster
has had no worker at all for :data:`WORKER_TIMEOUT_S`, the unfinished archives
become failed rows instead of waiting forever (so does a scheduler that stops
answering).
"""

from __future__ import annotations

import asyncio
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from typing import Any

from ..exceptions import InputFileError, MissingExtraError
from .rows import RefitRow, reason_of

__all__ = ["CONNECT_TIMEOUT_S", "WORKER_TIMEOUT_S", "connect", "run_on_cluster"]

#: Default time to reach a Dask scheduler [s].
CONNECT_TIMEOUT_S = 10.0
#: Default time a Dask cluster may have no worker before the unfinished archives fail [s].
WORKER_TIMEOUT_S = 60.0
_POLL_S = 0.2


def connect(scheduler: str, timeout_s: float) -> Any:
    """Connect to a Dask scheduler, or raise one line within about ``timeout_s``."""
    try:
        from distributed import Client
        from distributed.comm import connect as open_comm
    except ImportError:
        raise MissingExtraError(
            "a Dask scheduler needs Dask: pip install 'sysid_jms[dask]'"
        ) from None

    async def reach() -> None:
        comm = await open_comm(scheduler, timeout=timeout_s)
        await comm.close()

    def probe() -> None:  # in a thread of its own: the caller may run an event loop
        with ThreadPoolExecutor(1) as pool:
            pool.submit(asyncio.run, reach()).result()

    where = f"the Dask scheduler at {scheduler!r}"
    try:
        probe()  # malformed: at once; unreachable: within the timeout; no client left over
        return Client(scheduler, timeout=timeout_s, set_as_default=False)
    except Exception as exc:  # noqa: BLE001 - any failure to connect is one line
        if isinstance(exc, OSError):  # refused, unresolvable, or silent: timed out
            raise InputFileError(f"cannot reach {where} within {timeout_s:g} s") from None
        raise InputFileError(f"cannot use {where}: {reason_of(exc)}") from None


def run_on_cluster(
    client: Any,
    archives: list[str],
    out: str,
    plain: dict[str, Any],
    force: bool,
    on_done: Callable[[RefitRow], None] | None,
    task: Callable[[str, str, dict[str, Any], bool], RefitRow],
    worker_timeout_s: float,
) -> list[RefitRow]:
    """Run ``task`` for every archive on the cluster; return the rows in the archives' order.

    The client is closed at the end. A task that raises, or is lost after its
    retries, is a failed row; when the cluster has had no worker for
    ``worker_timeout_s``, every unfinished archive is a failed row.
    """
    results: dict[str, RefitRow] = {}

    def record(a: str, row: RefitRow) -> None:
        results[a] = row
        if on_done:
            on_done(row)

    try:
        n = len(archives)
        futures = client.map(
            task, archives, [out] * n, [plain] * n, [force] * n, pure=False, retries=2
        )
        pending = dict(zip(futures, archives, strict=True))
        last_worker = time.monotonic()
        while pending:
            done = [f for f in pending if f.done()]
            for fut in done:
                a = pending.pop(fut)
                try:
                    row = fut.result()
                except Exception as exc:  # noqa: BLE001 - a lost task is a failed row, not a crash
                    row = RefitRow(
                        a, "failed", f"task lost on the cluster: {reason_of(exc)}", "", {}
                    )
                record(a, row)
            if done or not pending:
                continue
            if _has_workers(client):
                last_worker = time.monotonic()
            elif time.monotonic() - last_worker > worker_timeout_s:
                reason = f"no Dask worker for {worker_timeout_s:g} s; not fitted"
                for a in pending.values():
                    record(a, RefitRow(a, "failed", reason, "", {}))
                _quietly(client.cancel, list(pending))
                break
            time.sleep(_POLL_S)
    finally:
        _quietly(client.close, timeout=5)
    return [results[a] for a in archives]


def _has_workers(client: Any) -> bool:
    """Whether the cluster has a worker now (a scheduler that does not answer: no)."""
    try:
        return bool(client.nthreads(callback_timeout=5))
    except Exception:  # noqa: BLE001 - a scheduler that is gone has no workers either
        return False


def _quietly(action: Callable[..., Any], *args: Any, **kwargs: Any) -> None:
    try:
        action(*args, **kwargs)
    except Exception:  # noqa: BLE001 - clean-up of a cluster that may be gone
        pass
