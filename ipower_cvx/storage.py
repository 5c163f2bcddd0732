"""Where a log lives: a Parquet file or a folder of parts (Hive-partitioned folders among
them), on the local disk or at a URI that pyarrow's filesystems read (``s3://``, ``gs://``,
``abfs://``, ``hdfs://``, ``file://``), opened from the footers alone and checked to agree.

pyarrow only (no pandas: the ``act`` command reads its contexts through this module, and starts
fast). A store's endpoint and credentials come from the environment, as pyarrow and the AWS
tools read them (``AWS_ENDPOINT_URL``, ``AWS_ACCESS_KEY_ID``, ...), or from
:func:`set_storage_options` (``--storage-option KEY=VALUE``: the keyword arguments of the
scheme's pyarrow filesystem, such as ``endpoint_override`` or ``region`` for S3).
"""

from __future__ import annotations

import os
import re
from datetime import timedelta
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path, PurePosixPath
from typing import Any

from .errors import LogReadError, LogValidationError, ParameterError, StoreError, first_line

#: the schemes read through pyarrow's filesystems (``file://`` is the local disk)
SCHEMES = ("s3", "gs", "gcs", "abfs", "abfss", "hdfs", "viewfs", "file")
_URI = re.compile(r"^([A-Za-z][A-Za-z0-9+.-]*)://")
#: --storage-option KEY=VALUE, for every store opened after (see set_storage_options)
_OPTIONS: dict[str, Any] = {}
#: how long one call to a store may take, in seconds (IPOWER_CVX_STORE_TIMEOUT overrides)
STORE_SECONDS = 120.0
#: words of a store's error that say what failed (pyarrow passes the SDKs' messages on)
_DENIED = ("access_denied", "accessdenied", "access denied", "forbidden", "http status 403",
           "invalidaccesskeyid", "signaturedoesnotmatch", "permission denied", "unauthorized",
           "http status 401", "credentials")
_UNREACHABLE = ("network_connection", "couldn't connect", "could not connect", "curlcode",
                "connection refused", "connection reset", "timed out", "timeout",
                "resolve host", "unreachable", "broken pipe")


def is_uri(path: Any) -> bool:
    """Whether ``path`` names a store by URI (``s3://bucket/logs``), not a local path."""
    return isinstance(path, str) and _URI.match(path) is not None


def local_path(path: str | os.PathLike) -> str | os.PathLike:
    """``path`` with a ``file://`` scheme (any case) taken off: the local path it names."""
    if is_uri(path) and str(path)[:7].lower() == "file://":
        return str(path)[7:]
    return path


def canonical(path: str | os.PathLike) -> Path | str:
    """Where ``path`` points, to compare outputs with inputs: a local path (``file://`` ones
    too) resolved; a store's URI with its scheme in lower case and no trailing slash (an object
    and the folder of the same name are one place: writing the one shadows the other)."""
    path = local_path(path)
    if not is_uri(path):
        return Path(path).resolve()
    scheme, rest = str(path).split("://", 1)
    return f"{scheme.lower()}://{rest.rstrip('/')}"


def set_storage_options(options: Mapping[str, str]) -> None:
    """Keyword arguments for the filesystems of the URIs opened from now on (strings, as the
    command line gives them: numbers and true/false are converted)."""
    _OPTIONS.clear()
    for key, value in options.items():
        if not re.fullmatch(r"[a-z_]+", key):
            raise ParameterError(f"--storage-option {key}={value}: KEY is an argument name of "
                                 "the store's pyarrow filesystem (endpoint_override, region, ...)")
        _OPTIONS[key] = _option_value(value)


def _option_value(text: str) -> Any:
    """A command-line value as the filesystem takes it: true/false for a flag, else the text
    itself (a key made of digits stays a string); :func:`_typed_options` converts the few
    numeric arguments."""
    if text.lower() in ("true", "false"):
        return text.lower() == "true"
    return text


#: the filesystems' arguments that are not strings, and how a command-line value becomes one
_NOT_STRINGS: dict[str, Any] = {
    "connect_timeout": float, "request_timeout": float, "port": int, "replication": int,
    "buffer_size": int, "default_block_size": int,
    "retry_time_limit": lambda text: timedelta(seconds=float(text)),
}


def _typed_options() -> dict[str, Any]:
    """The options given, each as its filesystem argument takes it: the few arguments that are
    numbers (:data:`_NOT_STRINGS`) converted, every other value the string it is (a key made
    of digits included)."""
    options = {}
    for key, value in _OPTIONS.items():
        if isinstance(value, str) and key in _NOT_STRINGS:
            try:
                value = _NOT_STRINGS[key](value)
            except ValueError:
                raise ParameterError(f"--storage-option {key}={value}: must be a number") \
                    from None
        options[key] = value
    return options


def _store_seconds() -> float:
    text = os.environ.get("IPOWER_CVX_STORE_TIMEOUT")
    if text is None:
        return STORE_SECONDS
    try:
        seconds = float(text)
    except ValueError:
        seconds = float("nan")
    if not seconds > 0 or seconds == float("inf"):
        raise ParameterError(f"IPOWER_CVX_STORE_TIMEOUT={text}: must be a number of seconds > 0")
    return seconds


def store_error(uri: str, exc: BaseException) -> StoreError:
    """The one line for a store's failure, named for what failed: access denied, the store
    unreachable, or another failure of the store (its first line)."""
    reason = _reason(exc)
    text = reason.lower()
    if any(word in text for word in _DENIED):
        return StoreError(f"{uri}: access denied by the store ({reason}): check the "
                          "credentials (AWS_ACCESS_KEY_ID, --storage-option access_key=...)")
    if any(word in text for word in _UNREACHABLE):
        return StoreError(f"{uri}: the store is unreachable ({reason}): check the endpoint "
                          "(AWS_ENDPOINT_URL, --storage-option endpoint_override=...) and the "
                          "network")
    return StoreError(f"{uri}: the store failed ({reason})")


#: the store calls still running (each one's thread adds and removes its own token)
_IN_FLIGHT: set[object] = set()


def calls_in_flight() -> bool:
    """Whether a store call given up on (timed out, or left by an interrupt) still runs. The
    interpreter's exit then waits on it inside pyarrow's S3 shutdown, so the command ends with
    ``os._exit`` instead (see :func:`ipower_cvx.cli.main`)."""
    return bool(_IN_FLIGHT)


def store_call(uri: str, call: Any) -> Any:
    """``call()``, a request to the store of ``uri``, bounded in time and interruptible.

    The request runs in a thread of its own while this one waits on an event, so that
    Ctrl-C and SIGTERM stop the command at once (a call blocked inside pyarrow would delay the
    signal until it returns: minutes, for a store that never answers) and a call that takes
    longer than ``IPOWER_CVX_STORE_TIMEOUT`` seconds (default :data:`STORE_SECONDS`) is one
    :class:`StoreError`. A store's own failure is one :class:`StoreError` too
    (:func:`store_error`); an error of ours passes through."""
    import threading

    import pyarrow as pa

    seconds = _store_seconds()
    outcome: dict[str, Any] = {}
    done, token = threading.Event(), object()

    def run() -> None:
        try:
            outcome["value"] = call()
        except BaseException as exc:  # handed to the waiting thread
            outcome["error"] = exc
        finally:
            _IN_FLIGHT.discard(token)
            done.set()

    _IN_FLIGHT.add(token)
    threading.Thread(target=run, name="ipower-cvx-store", daemon=True).start()
    # an Event, not Thread.join: a join that a signal interrupts marks the thread as stopped
    # (CPython's bpo-45274 handling) though it still runs
    if not done.wait(seconds):
        raise StoreError(f"{uri}: no answer from the store in {seconds:g} s: check the endpoint "
                         "and the network (IPOWER_CVX_STORE_TIMEOUT sets the limit)")
    error = outcome.get("error")
    if error is None:
        return outcome["value"]
    if isinstance(error, (LogReadError, LogValidationError, ParameterError)) or not isinstance(
            error, (OSError, pa.ArrowException)):
        raise error
    raise unreadable(uri, error) from None  # the store's failure, or the data's (ArrowInvalid)


@dataclass(frozen=True)
class Store:
    """A URI's filesystem and the path in it (``bucket/key`` for S3)."""

    scheme: str
    filesystem: Any
    path: str

    def name(self, path: str) -> str:
        """``path`` in this store as a URI, for messages."""
        return f"{self.scheme}://{path}"


def open_store(uri: str) -> Store:
    """The filesystem of ``uri`` (its options from the environment and
    :func:`set_storage_options`); a store that cannot be set up is one :class:`LogReadError`."""
    from pyarrow import fs

    scheme, path = uri.split("://", 1)
    scheme = scheme.lower()
    if scheme not in SCHEMES:
        raise LogReadError(f"{uri}: unknown scheme {scheme}:// (pyarrow's filesystems read "
                           f"{', '.join(s + '://' for s in SCHEMES)})")
    import pyarrow as pa

    try:
        if scheme == "s3":
            return Store(scheme, fs.S3FileSystem(**_s3_options()), path.rstrip("/"))
        if scheme in ("gs", "gcs") and "retry_time_limit" not in _OPTIONS:
            # bounded: without credentials its default retries for 15 minutes
            options = {"retry_time_limit": timedelta(seconds=min(_store_seconds(), 30.0))}
            bucket, _, key = path.partition("/")
            return Store(scheme, fs.GcsFileSystem(**options, **_typed_options()),
                         f"{bucket}/{key}".rstrip("/"))
        if _OPTIONS:
            kind = {"gs": fs.GcsFileSystem, "gcs": fs.GcsFileSystem, "abfs": fs.AzureFileSystem,
                    "abfss": fs.AzureFileSystem, "hdfs": fs.HadoopFileSystem,
                    "viewfs": fs.HadoopFileSystem, "file": fs.LocalFileSystem}[scheme]
            return Store(scheme, kind(**_typed_options()), path.rstrip("/"))
        filesystem, inner = fs.FileSystem.from_uri(uri)
        return Store(scheme, filesystem, inner.rstrip("/"))
    except (TypeError, ValueError, OSError, pa.ArrowException) as exc:
        unknown = re.search(r"unexpected keyword argument '([^']+)'", str(exc))
        if isinstance(exc, TypeError) and unknown:
            raise LogReadError(f"{uri}: --storage-option {unknown.group(1)}=...: not an "
                               f"argument of the {scheme}:// store's pyarrow filesystem"
                               ) from None
        raise LogReadError(f"{uri}: cannot open the store ({first_line(exc)})") from None


def _s3_options() -> dict[str, Any]:
    """S3FileSystem's arguments: the endpoint of an S3-compatible server from
    AWS_ENDPOINT_URL(_S3) unless given, bounded timeouts and retries (an unreachable endpoint
    fails in seconds, not minutes), then the options given."""
    from pyarrow import fs

    options: dict[str, Any] = {"connect_timeout": 5.0, "request_timeout": 30.0,
                               "retry_strategy": fs.AwsStandardS3RetryStrategy(max_attempts=3)}
    endpoint = os.environ.get("AWS_ENDPOINT_URL_S3") or os.environ.get("AWS_ENDPOINT_URL")
    if endpoint and "endpoint_override" not in _OPTIONS:
        scheme, _, host = endpoint.rpartition("://")
        options.update(endpoint_override=host, scheme=scheme or "https")
    region = os.environ.get("AWS_REGION") or os.environ.get("AWS_DEFAULT_REGION")
    if region:
        options["region"] = region
    return {**options, **_typed_options()}


@dataclass(frozen=True)
class ParquetParts:
    """The files of a Parquet log (one file, or a folder of parts), checked to agree."""

    files: tuple[str, ...]
    #: the schema every part shares (names and types), the partition keys' fields last
    schema: Any
    rows: int
    #: per file, the Hive partition keys its folders name (``rollout=3/``): name -> value
    keys: tuple[dict[str, Any], ...] = ()
    #: the store the files are in (their paths are its own); None: the local disk
    store: Store | None = None

    @property
    def key_names(self) -> tuple[str, ...]:
        return tuple(self.keys[0]) if self.keys else ()

    @property
    def filesystem(self) -> Any:
        return None if self.store is None else self.store.filesystem

    def name(self, file: str) -> str:
        """A file as messages name it (a URI for a store's)."""
        return file if self.store is None else self.store.name(file)

    def open(self, file: str, **options: Any) -> Any:
        """A ``pyarrow.parquet.ParquetFile`` of one of the files."""
        import pyarrow.parquet as pq

        if self.store is None:
            return pq.ParquetFile(file, **options)
        return store_call(self.name(file), lambda: pq.ParquetFile(
            file, filesystem=self.filesystem, **options))

    def iter_batches(self, file: str, batch_size: int, columns: Sequence[str] | None = None,
                     **options: Any) -> Any:
        """The record batches of one of the files; in a store each read is a
        :func:`store_call` (bounded in time, interruptible, its failure named as the store's)."""
        batches = self.open(file, **options).iter_batches(batch_size=batch_size,
                                                           columns=columns)
        if self.store is None:
            yield from batches
            return
        end = object()
        while (batch := store_call(self.name(file), lambda: next(batches, end))) is not end:
            yield batch

    def file_columns(self, columns: Sequence[str]) -> list[str]:
        """The ``columns`` the files store (the partition keys are in their folders' names)."""
        return [c for c in columns if c not in self.key_names]

    def with_keys(self, index: int, table: Any, columns: Sequence[str]) -> Any:
        """A table (or record batch) of file ``index`` with the partition keys among
        ``columns`` appended as constant columns, typed as the schema says."""
        return add_keys(table, {name: (value, self.schema.field(name).type)
                                for name, value in self.keys[index].items() if name in columns})

    def read(self, columns: Sequence[str]):
        """The whole log's ``columns`` as one Arrow table."""
        where = (self.files[0] if len(self.files) == 1
                 else str(PurePosixPath(self.files[0]).parent))
        if self.store is not None:
            return store_call(self.name(where), lambda: self._read(where, columns))
        return self._read(where, columns)

    def _read(self, where: str, columns: Sequence[str]):
        import pyarrow as pa
        import pyarrow.dataset as ds
        import pyarrow.parquet as pq
        from pyarrow import fs

        try:
            if self.keys:  # file by file: each with its folders' keys
                return pa.concat_tables(
                    self.with_keys(i, pq.read_table(file, columns=self.file_columns(columns),
                                                    memory_map=self.store is None,
                                                    filesystem=self.filesystem), columns)
                    for i, file in enumerate(self.files))
            # memory-mapped on the local disk: the pages are decoded from the page cache,
            # without a read into buffers first (a quarter faster); the columns are copied out
            # while validated
            return ds.dataset(list(self.files), schema=self.schema, format="parquet",
                              filesystem=self.filesystem or fs.LocalFileSystem(use_mmap=True)
                              ).to_table(columns=list(columns))
        except (pa.ArrowException, OSError) as exc:
            raise unreadable(self.name(where), exc) from None


def add_keys(table: Any, keys: dict[str, tuple[Any, Any]]) -> Any:
    """``table`` (or a record batch) with constant columns: name -> (value, Arrow type)."""
    import pyarrow as pa

    for name, (value, kind) in keys.items():
        column = pa.array([value] * table.num_rows, type=kind)
        table = table.append_column(pa.field(name, kind), column)
    return table


def _hive_keys(base: str, files: list[str], folder: bool, names: list[str]
               ) -> tuple[dict[str, str], ...]:
    """Each file's partition keys, from its folders' ``key=value`` names under the ``folder``
    ``base`` (as pyarrow's Hive partitioning reads them: values URL-decoded), checked to be the
    same keys for every file; () when no folder names one. ``names``: the files in messages."""
    from urllib.parse import unquote

    keys = []
    for file in files:
        folders = PurePosixPath(file).relative_to(base).parts[:-1] if folder else ()
        keys.append({part.split("=", 1)[0]: unquote(part.split("=", 1)[1])
                     for part in folders if "=" in part and not part.startswith("=")})
    if not any(keys):
        return ()
    for name, these in zip(names, keys):
        if list(these) != list(keys[0]):
            missing = next(iter(set(keys[0]) ^ set(these)), next(iter(keys[0]), ""))
            raise LogValidationError(missing, f"{name} and {names[0]} are in folders of other "
                                     "partition keys: the parts of a Hive-partitioned folder "
                                     "must name the same keys, in the same order")
    return tuple(keys)


def _key_type(name: str, values: list[str]) -> Any:
    """The Arrow type of a partition key, inferred from all its values: whole numbers int64,
    other numbers float64, else string."""
    import pyarrow as pa

    if all(re.fullmatch(r"[+-]?\d+", v) for v in values):
        if all(-2 ** 63 <= int(v) < 2 ** 63 for v in values):
            return pa.int64()
        raise LogValidationError(name, "a partition key's whole numbers must fit in int64")
    try:
        [float(v) for v in values]
        return pa.float64()
    except ValueError:
        return pa.string()


def _part_files(path: Path) -> list[Path]:
    """A file, or a folder's files in name order (like pyarrow, names starting with '.' or
    '_' are skipped: Spark's _SUCCESS, hidden files)."""
    if path.is_file():
        return [path]

    def unlisted(exc: OSError) -> None:  # a folder that cannot be read is not an empty one
        raise LogReadError(f"{exc.filename}: cannot list this folder ({exc.strerror})")

    found = []
    for folder, subfolders, names in os.walk(path, onerror=unlisted, followlinks=True):
        subfolders[:] = [name for name in subfolders if not name.startswith((".", "_"))]
        found += [Path(folder, name) for name in names if not name.startswith((".", "_"))]
    return sorted(file for file in found if file.is_file())


def _store_files(store: Store, uri: str) -> tuple[list[str], bool]:
    """(a store's file, or its folder's files in name order, skipping the same names as on
    disk; whether ``uri`` is a folder). A store that cannot be reached, a missing bucket or
    denied credentials is one :class:`LogReadError` naming ``uri``."""
    from pyarrow import fs

    info = store_call(uri, lambda: store.filesystem.get_file_info(store.path))
    if info.type == fs.FileType.File:
        return [store.path], False
    if info.type != fs.FileType.NotFound:
        found = store_call(uri, lambda: store.filesystem.get_file_info(
            fs.FileSelector(store.path, recursive=True)))
    if info.type == fs.FileType.NotFound:
        check_bucket(store, uri)
        raise LogReadError(f"{uri}: no such file")
    base = PurePosixPath(store.path)
    return sorted(f.path for f in found if f.type == fs.FileType.File and not any(
        part.startswith((".", "_")) for part in PurePosixPath(f.path).relative_to(base).parts)
    ), True


def check_bucket(store: Store, uri: str) -> None:
    """An S3 URI's bucket exists (a missing one is named as such, not as a missing file)."""
    from pyarrow import fs

    bucket = store.path.split("/", 1)[0]
    if store.scheme != "s3" or not bucket:
        return
    missing = store_call(uri, lambda: store.filesystem.get_file_info(bucket).type
                         == fs.FileType.NotFound)
    if missing:
        raise LogReadError(f"{uri}: no such bucket {bucket!r}")


def parquet_parts(path: str | os.PathLike) -> ParquetParts:
    """Open a Parquet file or folder, on disk or at a URI, from its footers alone: every part
    must be readable, name each column once, and agree with the first part in names and types
    (the same rules in memory, streamed and on Dask); an error names the file(s) and the
    column."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    path = local_path(path)
    store = open_store(str(path)) if is_uri(path) else None
    if store is not None:
        files, folder = _store_files(store, str(path))
        base = store.path
    else:
        local = Path(path)
        if not local.exists():
            raise LogReadError(f"{local}: no such file")
        files, folder, base = [str(f) for f in _part_files(local)], local.is_dir(), str(local)
    if not files:
        raise LogReadError(f"{path}: a folder with no Parquet file in it")
    names = files if store is None else [store.name(f) for f in files]
    filesystem = None if store is None else store.filesystem
    first_schema, first_file, rows = None, "", 0
    for file, name in zip(files, names):
        try:
            meta = (pq.read_metadata(file) if filesystem is None else store_call(
                name, lambda: pq.read_metadata(file, filesystem=filesystem)))
            schema = meta.schema.to_arrow_schema()
        except (pa.ArrowException, OSError) as exc:
            raise unreadable(name, exc) from None
        columns = schema.names
        if len(set(columns)) != len(columns):
            twice = next(n for i, n in enumerate(columns) if n in columns[:i])
            raise LogValidationError(twice, f"appears twice in {name}: every column needs a "
                                     "name of its own")
        rows += meta.num_rows
        if first_schema is None:
            first_schema, first_file = schema, name
            continue
        _check_agree(first_schema, first_file, schema, name)
    keys = _hive_keys(base, files, folder, names)
    assert first_schema is not None  # at least one file
    if keys:
        for key in keys[0]:
            if key in first_schema.names:
                raise LogValidationError(key, f"is both a partition key (in the folder names "
                                         f"under {path}) and a column of {first_file}")
            first_schema = first_schema.append(pa.field(key, _key_type(key, [k[key] for k in keys])))
        keys = tuple({key: _typed(value, first_schema.field(key).type)
                      for key, value in k.items()} for k in keys)
    return ParquetParts(files=tuple(files), schema=first_schema, rows=rows, keys=keys,
                        store=store)


def _check_agree(first_schema: Any, first_file: str, schema: Any, file: str) -> None:
    """A part has the first part's columns, with the same types."""
    names = schema.names
    for name in dict.fromkeys(first_schema.names + names):
        if name not in names or name not in first_schema.names:
            has, lacks = (first_file, file) if name not in names else (file, first_file)
            raise LogValidationError(name, f"in {has} but not in {lacks}: the parts of a "
                                     "folder must have the same columns")
        a, b = first_schema.field(name).type, schema.field(name).type
        if a != b:
            raise LogValidationError(name, f"{file} stores it as {b}, {first_file} as {a}: "
                                     "the parts of a folder must agree in types")


def _typed(value: str, kind: Any) -> Any:
    import pyarrow as pa

    return int(value) if kind == pa.int64() else float(value) if kind == pa.float64() else value


def unreadable(path: str | os.PathLike, exc: BaseException) -> LogReadError:
    """The one-line error for a file pyarrow cannot read: the file, and the first line of
    pyarrow's reason (its messages run over several lines, and may hold a whole schema); at a
    URI, a failure of the store itself (denied, unreachable, lost mid-read) is named as the
    store's (:func:`store_error`)."""
    import pyarrow as pa

    if isinstance(exc, LogReadError):  # already said (a store's failure, by store_call)
        return exc
    if is_uri(path) and isinstance(exc, (OSError, pa.ArrowException)) \
            and not isinstance(exc, pa.ArrowInvalid):
        return store_error(str(path), exc)  # the store failed, not the file's format
    return LogReadError(f"{path}: not a readable Parquet file ({_reason(exc)})")


def _reason(exc: BaseException) -> str:
    """pyarrow's reason in one line: its first, cut at 200 characters (its messages run over
    several lines, and may hold a whole schema)."""
    reason = first_line(exc)
    return reason[:200] + "..." if len(reason) > 200 else reason
