"""Where a log lives: a Parquet file or a folder of parts (Hive-partitioned folders among
them), opened from the footers alone and checked to agree, with pyarrow only (no pandas: the
``act`` command reads its contexts through this module, and starts fast)."""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from collections.abc import Sequence
from typing import Any

from .errors import LogReadError, LogValidationError, first_line


@dataclass(frozen=True)
class ParquetParts:
    """The files of a Parquet log (one file, or a folder of parts), checked to agree."""

    files: tuple[str, ...]
    #: the schema every part shares (names and types), the partition keys' fields last
    schema: Any
    rows: int
    #: per file, the Hive partition keys its folders name (``rollout=3/``): name -> value
    keys: tuple[dict[str, Any], ...] = ()

    @property
    def key_names(self) -> tuple[str, ...]:
        return tuple(self.keys[0]) if self.keys else ()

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
        import pyarrow as pa
        import pyarrow.dataset as ds
        from pyarrow import fs

        if self.keys:  # file by file: each with its folders' keys
            try:
                return pa.concat_tables(
                    self.with_keys(i, pq_table(file, self.file_columns(columns)), columns)
                    for i, file in enumerate(self.files))
            except (pa.ArrowException, OSError) as exc:
                raise unreadable(Path(self.files[0]).parent, exc) from None
        try:
            # memory-mapped: the pages are decoded from the page cache, without a read into
            # buffers first (a quarter faster); the columns are copied out while validated
            return ds.dataset(list(self.files), schema=self.schema, format="parquet",
                              filesystem=fs.LocalFileSystem(use_mmap=True)
                              ).to_table(columns=list(columns))
        except (pa.ArrowException, OSError) as exc:
            raise unreadable(self.files[0] if len(self.files) == 1 else Path(self.files[0]).parent,
                             exc) from None


def pq_table(path: str, columns: Sequence[str]) -> Any:
    """One Parquet file's ``columns``, memory-mapped."""
    import pyarrow.parquet as pq

    return pq.read_table(path, columns=list(columns), memory_map=True)


def add_keys(table: Any, keys: dict[str, tuple[Any, Any]]) -> Any:
    """``table`` (or a record batch) with constant columns: name -> (value, Arrow type)."""
    import pyarrow as pa

    for name, (value, kind) in keys.items():
        column = pa.array([value] * table.num_rows, type=kind)
        table = table.append_column(pa.field(name, kind), column)
    return table


def _hive_keys(path: Path, files: list[Path]) -> tuple[dict[str, str], ...]:
    """Each file's partition keys, from its folders' ``key=value`` names under ``path`` (as
    pyarrow's Hive partitioning reads them: values URL-decoded), checked to be the same keys
    for every file; () when no folder names one."""
    from urllib.parse import unquote

    keys = []
    for file in files:
        folders = file.relative_to(path).parts[:-1] if path.is_dir() else ()
        keys.append({part.split("=", 1)[0]: unquote(part.split("=", 1)[1])
                     for part in folders if "=" in part and not part.startswith("=")})
    if not any(keys):
        return ()
    for file, these in zip(files, keys):
        if list(these) != list(keys[0]):
            missing = next(iter(set(keys[0]) ^ set(these)), next(iter(keys[0]), ""))
            raise LogValidationError(missing, f"{file} and {files[0]} are in folders of other "
                                     "partition keys: the parts of a Hive-partitioned folder "
                                     "must name the same keys, in the same order")
    return tuple(keys)


def _key_type(name: str, values: list[str]) -> Any:
    """The Arrow type of a partition key, inferred from all its values: whole numbers int64,
    other numbers float64, else string."""
    import re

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


def parquet_parts(path: str | os.PathLike) -> ParquetParts:
    """Open a Parquet file or folder from its footers alone: every part must be readable, name
    each column once, and agree with the first part in names and types (the same rules in
    memory, streamed and on Dask); an error names the file(s) and the column."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    path = Path(path)
    if not path.exists():
        raise LogReadError(f"{path}: no such file")
    files = _part_files(path)
    if not files:
        raise LogReadError(f"{path}: a folder with no Parquet file in it")
    first_schema, first_file, rows = None, None, 0
    for file in files:
        try:
            meta = pq.read_metadata(file)
            schema = meta.schema.to_arrow_schema()
        except (pa.ArrowException, OSError) as exc:
            raise unreadable(file, exc) from None
        names = schema.names
        if len(set(names)) != len(names):
            twice = next(n for i, n in enumerate(names) if n in names[:i])
            raise LogValidationError(twice, f"appears twice in {file}: every column needs a "
                                     "name of its own")
        rows += meta.num_rows
        if first_schema is None:
            first_schema, first_file = schema, file
            continue
        for name in dict.fromkeys(first_schema.names + names):
            if name not in names or name not in first_schema.names:
                has, lacks = (first_file, file) if name not in names else (file, first_file)
                raise LogValidationError(name, f"in {has} but not in {lacks}: the parts of a "
                                         "folder must have the same columns")
            a, b = first_schema.field(name).type, schema.field(name).type
            if a != b:
                raise LogValidationError(name, f"{file} stores it as {b}, {first_file} as {a}: "
                                         "the parts of a folder must agree in types")
    keys = _hive_keys(path, files)
    assert first_schema is not None  # at least one file
    if keys:
        for name in keys[0]:
            if name in first_schema.names:
                raise LogValidationError(name, f"is both a partition key (in the folder names "
                                         f"under {path}) and a column of {first_file}")
            kind = _key_type(name, [k[name] for k in keys])
            first_schema = first_schema.append(pa.field(name, kind))
        keys = tuple({name: _typed(value, first_schema.field(name).type)
                      for name, value in k.items()} for k in keys)
    return ParquetParts(files=tuple(str(f) for f in files), schema=first_schema, rows=rows,
                        keys=keys)


def _typed(value: str, kind: Any) -> Any:
    import pyarrow as pa

    return int(value) if kind == pa.int64() else float(value) if kind == pa.float64() else value


def unreadable(path: str | os.PathLike, exc: BaseException) -> LogReadError:
    """The one-line error for a file pyarrow cannot read: the file, and the first line of
    pyarrow's reason (its messages run over several lines, and may hold a whole schema)."""
    reason = first_line(exc)
    if len(reason) > 200:
        reason = reason[:200] + "..."
    return LogReadError(f"{path}: not a readable Parquet file ({reason})")
