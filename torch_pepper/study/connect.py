"""Reaching an Optuna storage by URL (:func:`connect`), retrying where a storage is briefly
away (:class:`RetryingStorage`), and the search's state as storage attributes
(:func:`write_blob`, :func:`read_blob`: ``torch.save`` bytes, base64, in chunks)."""

from __future__ import annotations

import base64
import io
import json
import sys
import time
import warnings
from pathlib import Path
from typing import Any

__all__ = ["CHUNK", "RetryingStorage", "StorageUnreachable", "connect", "default_url", "read_blob", "write_blob"]

#: Characters per attribute of a chunked value: within every RDB's text column (MySQL's TEXT
#: holds 65535 bytes) and far below a gRPC message's 4 MB.
CHUNK = 60_000


class StorageUnreachable(ConnectionError):
    """The storage cannot be reached (no server, a wrong URL, a file that cannot be made)."""


def default_url(name: str) -> str:
    """The storage of a study when none is given: the SQLite file ``<name>.db`` here."""
    return f"sqlite:///{name}.db"


def _transient(exc: BaseException) -> bool:
    """Whether ``exc`` is a storage being briefly away (gRPC proxy down, SQLite busy, a
    dropped database connection), worth retrying."""
    try:
        import grpc

        if isinstance(exc, grpc.RpcError):
            return exc.code() in (grpc.StatusCode.UNAVAILABLE, grpc.StatusCode.DEADLINE_EXCEEDED)
    except ImportError:
        pass
    from optuna.exceptions import StorageInternalError

    if isinstance(exc, StorageInternalError):
        text = str(exc.__cause__ or exc).lower()
        return any(w in text for w in ("locked", "connect", "closed", "timeout", "server"))
    return False


class RetryingStorage:
    """``storage`` with each call retried while it fails as :func:`_transient` says, for at
    most ``retry`` seconds (one line on stderr when a retry starts), then
    :class:`StorageUnreachable`. A call whose answer was lost may have been applied: the
    study's design tolerates it (a trial made twice stays pending until its timeout)."""

    def __init__(self, storage, url: str, retry: float = 60.0) -> None:
        self._storage, self._url, self._retry = storage, url, float(retry)

    def __getattr__(self, name: str) -> Any:
        method = getattr(self._storage, name)
        if not callable(method):
            return method

        def call(*args, **kwargs):
            start, pause, told = time.monotonic(), 0.05, False
            while True:
                try:
                    return method(*args, **kwargs)
                except Exception as exc:
                    if not _transient(exc):
                        raise
                    if time.monotonic() - start > self._retry:
                        raise StorageUnreachable(
                            f"the storage {self._url} could not be reached for {self._retry:g} s ({_line(exc)}); "
                            "check that it runs and the URL is right, then try again: nothing told is lost"
                        ) from None
                    if not told:
                        print(f"torch-pepper study: the storage {self._url} is away ({_line(exc)}); retrying "
                              f"for up to {self._retry:g} s", file=sys.stderr, flush=True)
                        told = True
                    time.sleep(pause)
                    pause = min(1.0, pause * 2)

        return call


def _line(exc: BaseException) -> str:
    text = exc.details() if hasattr(exc, "details") and callable(exc.details) else str(exc)
    return " ".join(f"{type(exc).__name__}: {text}".split())[:200]


def _sqlite(url: str):
    """An RDB storage on an SQLite file, in WAL mode with a 60 s busy timeout (writers wait for
    each other instead of failing; readers never wait)."""
    import optuna
    from sqlalchemy import event

    path = url[len("sqlite:///"):]
    if path and path != ":memory:" and not Path(path).parent.exists():
        raise StorageUnreachable(f"the storage {url}: the folder {Path(path).parent} does not exist; make it or "
                                 "choose another path")
    storage = optuna.storages.RDBStorage(url, engine_kwargs={"connect_args": {"timeout": 60}})

    @event.listens_for(storage.engine, "connect")
    def _pragmas(conn, _record) -> None:
        cur = conn.cursor()
        cur.execute("PRAGMA journal_mode=WAL")
        cur.execute("PRAGMA synchronous=NORMAL")
        cur.close()

    storage.engine.dispose()  # the connections made before the pragmas
    return storage


def connect(url: str, *, retry: float = 60.0) -> RetryingStorage:
    """The Optuna storage at ``url``: ``sqlite:///FILE`` (WAL mode), any SQLAlchemy URL
    (``postgresql://...``, ``mysql+pymysql://...``), or ``grpc://HOST:PORT`` (Optuna's
    :class:`~optuna.storages.GrpcStorageProxy` to a ``run_grpc_proxy_server``), wrapped in
    :class:`RetryingStorage`.

    Raises:
        StorageUnreachable: it cannot be reached within ``retry`` seconds, with the reason.
        ModuleNotFoundError: optuna is not installed (the ``[study]`` extra).
    """
    try:
        import optuna
    except ModuleNotFoundError:
        raise ModuleNotFoundError("studies need optuna: pip install 'torch-pepper[study]'", name="optuna") from None
    quiet_locks()
    start = time.monotonic()
    while True:
        try:
            if url.startswith("grpc://"):
                host, _, port = url[len("grpc://"):].rpartition(":")
                if not port.isdigit():
                    raise StorageUnreachable(f"the storage URL {url} needs a port: grpc://HOST:PORT")
                with warnings.catch_warnings():  # experimental since Optuna 4.2: the reason to need >= 4.2
                    warnings.simplefilter("ignore", optuna.exceptions.ExperimentalWarning)
                    storage = optuna.storages.GrpcStorageProxy(host=host or "localhost", port=int(port))
                storage.get_all_studies()  # reach it now, not at the first use
            elif url.startswith("sqlite:///"):
                storage = _sqlite(url)
            else:
                storage = optuna.storages.RDBStorage(url)
            return RetryingStorage(storage, url, retry)
        except StorageUnreachable:
            raise
        except Exception as exc:
            if time.monotonic() - start > retry or not (_transient(exc) or "connect" in str(exc).lower()):
                raise StorageUnreachable(f"the storage {url} cannot be reached ({_line(exc)}); check the URL and that "
                                         "its server runs") from None
            time.sleep(0.5)


def write_blob(storage, study_id: int, key: str, obj: Any, *, as_json: bool = False) -> None:
    """``obj`` (anything ``torch.save`` takes; with ``as_json``, JSON values, read back
    without torch) as study system attributes ``key:0``, ``key:1``, ... and ``key:n`` (the
    count, written last)."""
    if as_json:
        text = json.dumps(obj)
    else:
        import torch

        buf = io.BytesIO()
        torch.save(obj, buf)
        text = base64.b64encode(buf.getvalue()).decode("ascii")
    chunks = [text[i:i + CHUNK] for i in range(0, len(text), CHUNK)] or [""]
    for i, chunk in enumerate(chunks):
        storage.set_study_system_attr(study_id, f"{key}:{i}", chunk)
    storage.set_study_system_attr(study_id, f"{key}:n", len(chunks))


def read_blob(attrs: dict, key: str, *, as_json: bool = False) -> Any:
    """The object :func:`write_blob` wrote under ``key``, from the study's system ``attrs``.

    A torch blob is a pickle (the searches' states hold Python objects): open only studies
    in a storage you trust, as with any pickle."""
    n = attrs[f"{key}:n"]
    text = "".join(attrs[f"{key}:{i}"] for i in range(n))
    if as_json:
        return json.loads(text)
    import torch

    return torch.load(io.BytesIO(base64.b64decode(text)), weights_only=False)


class _QuietLocks:
    """Drops Optuna's "A new study created" log line of the study locks (one per ask and tell)."""

    def filter(self, record) -> bool:
        return ":lock" not in record.getMessage()


def quiet_locks() -> None:
    import logging

    for name in ("optuna.storages._rdb.storage", "optuna.storages._in_memory", "optuna.storages._grpc.servicer",
                 "optuna.storages.journal._storage"):
        logger = logging.getLogger(name)
        if not any(isinstance(f, _QuietLocks) for f in logger.filters):
            logger.addFilter(_QuietLocks())
