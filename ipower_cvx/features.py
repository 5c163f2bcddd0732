"""Categorical columns in the design: one-hot levels or signed hashing.

A policy reads numeric columns as they are. A categorical column (strings, dictionary-encoded
strings, booleans or integers) becomes design columns of its own:

* **one-hot**: one column per level seen at fit time, every level kept (the ridge makes the
  redundant parametrisation identifiable); a level unseen at fit time gets zeros;
* **hashed** (``hash_bits`` B): every categorical column hashes ``column=value`` into one of
  2^B shared buckets with a sign, ``+1`` or ``-1`` (the hashing trick, as Vowpal Wabbit does);
  colliding values add up.

The hash is BLAKE2b (RFC 7693, ``hashlib.blake2b`` with an 8-byte digest) of the UTF-8 bytes
of ``column``, a NUL byte and the value's text: the same bucket on every process, machine and
Python version, unlike Python's own ``hash``. The first 8 digest bytes, read little-endian,
give a 64-bit integer h: the bucket is h mod 2^B, the sign is ``-1`` when bit 63 is set. A
value's text: a string itself, a boolean ``true`` or ``false``, an integer in decimal.

:class:`Features` is the design's column names, a tuple (what :attr:`Policy.features` and
:attr:`LoggedData.feature_names` hold), carrying the encoding that makes them. It travels in
the policy file (``"encoding"``), so that ``evaluate``, ``act`` and ``--init`` apply it to new
data. :class:`Encoding` asks for one before the levels are known: a reader gathers them (in
memory from the table, streamed and on Dask in a pass over the categorical columns) and
resolves it into :class:`Features`.

Only numpy and pyarrow are imported, so that ``act`` stays light.
"""

from __future__ import annotations

import hashlib
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from .errors import LogValidationError, ParameterError, PolicyFileError

#: the most levels a one-hot column may have (--max-levels): beyond it, hash
MAX_LEVELS = 100_000
#: the most hash bits: 2^23 buckets make a policy file of at least 2^23 x 42 bytes (a parameter
#: and a column name each), more than evaluate reads (policies.MAX_POLICY_BYTES, 256 MiB)
MAX_HASH_BITS = 22
HASH_BITS_RULE = (f"an integer in [1, {MAX_HASH_BITS}] (more buckets make a policy file "
                  "larger than evaluate reads)")
#: a categorical part wider than this many design columns is held sparse (CSR): its memory
#: then follows the rows' non-zeros, one per categorical column, not the columns
SPARSE_WIDTH = 64


def is_sparse(design: Any) -> bool:
    """Whether a design (or feature) matrix is a sparse one (CSR, :meth:`Features.design`)."""
    return not isinstance(design, np.ndarray)


def level_text(column: Any, name: str) -> Any:
    """A categorical column (an Arrow array, chunked array, or a pandas Series) as an Arrow
    string array of its values' texts; refused when it holds another type or a missing value."""
    import pyarrow as pa

    if not isinstance(column, (pa.Array, pa.ChunkedArray)):
        try:
            column = pa.array(column)  # a pandas Series: category -> dictionary, object -> str
        except (pa.ArrowException, TypeError, ValueError):
            raise LogValidationError(name, "a categorical column must hold strings, booleans "
                                     "or integers of one type") from None
    if isinstance(column, pa.ChunkedArray):
        column = column.combine_chunks()
    kind = column.type
    if pa.types.is_dictionary(kind):
        column, kind = column.dictionary_decode(), kind.value_type
    if not (pa.types.is_string(kind) or pa.types.is_large_string(kind)
            or pa.types.is_boolean(kind) or pa.types.is_integer(kind)):
        raise LogValidationError(name, f"a categorical column must hold strings, booleans or "
                                 f"integers, found {kind}")
    if column.null_count:
        bad = np.flatnonzero(np.asarray(column.is_null().to_numpy(zero_copy_only=False)))
        raise LogValidationError(name, "must not be missing (give missing values a level of "
                                 "their own, such as 'unknown')", int(bad.size), int(bad[0]))
    return column.cast(pa.string())


def _codes(text: Any) -> tuple[np.ndarray, list[str]]:
    """Each row's index into the distinct values, and those values."""
    encoded = text.dictionary_encode()
    return (np.asarray(encoded.indices.to_numpy(zero_copy_only=False), dtype=np.int64),
            encoded.dictionary.to_pylist())


def bucket(column: str, value: str, bits: int) -> tuple[int, float]:
    """The (bucket, sign) of ``column=value`` among 2^bits (see the module's docstring)."""
    digest = hashlib.blake2b(f"{column}\0{value}".encode(), digest_size=8).digest()
    h = int.from_bytes(digest, "little")
    return h & ((1 << bits) - 1), -1.0 if h >> 63 else 1.0


class Features(tuple):
    """The names of a design's columns, and how they are made: the ``numeric`` columns as
    they are, then each ``categorical`` column's one-hot ``levels`` (``column=level``), or,
    with ``hash_bits`` B, the 2^B shared buckets (``hash[k]``)."""

    numeric: tuple[str, ...]
    categorical: tuple[str, ...]
    levels: tuple[tuple[str, ...], ...] | None
    hash_bits: int | None

    #: whether the design is a CSR matrix (``scipy.sparse.csr_array``): numeric columns, the
    #: categorical part, the intercept's 1; by default when the categorical part is wider
    #: than :data:`SPARSE_WIDTH` (not in the policy file: decided again when it is read)
    sparse: bool

    def __new__(cls, numeric: Sequence[str], categorical: Sequence[str] = (),
                levels: Sequence[Sequence[str]] | None = None, hash_bits: int | None = None,
                sparse: bool | None = None):
        numeric, categorical = tuple(numeric), tuple(categorical)
        if hash_bits is not None:
            names = [f"hash[{k}]" for k in range(1 << hash_bits)]
        else:
            kept = tuple(tuple(str(level) for level in column) for column in (levels or ()))
            if len(kept) != len(categorical):
                raise ParameterError("one list of levels per categorical column is needed")
            names = [f"{c}={level}" for c, column in zip(categorical, kept) for level in column]
        self = super().__new__(cls, numeric + tuple(names))
        self.numeric, self.categorical, self.hash_bits = numeric, categorical, hash_bits
        self.levels = None if hash_bits is not None else kept
        self.sparse = self.width > SPARSE_WIDTH if sparse is None else bool(sparse)
        return self

    def __reduce__(self):  # pickled for Dask's workers: rebuilt from its fields
        return (Features, (self.numeric, self.categorical, self.levels, self.hash_bits,
                           self.sparse))

    @property
    def columns(self) -> tuple[str, ...]:
        """The raw columns read: the numeric ones, then the categorical ones."""
        return self.numeric + self.categorical

    @property
    def width(self) -> int:
        """The categorical part's design columns."""
        return len(self) - len(self.numeric)

    def _entries(self, raw: Sequence[Any]) -> tuple[list, np.ndarray]:
        """The categorical part, one entry per row and categorical column: [(columns,
        values)] per column, each of n rows (an unseen level: value 0, at its variable's first
        column), and which rows hold a level unseen at fit time (none where hashed)."""
        n = len(raw[0]) if raw else 0
        unseen = np.zeros(n, dtype=bool)
        entries = []
        offset = 0
        for j, (name, column) in enumerate(zip(self.categorical, raw)):
            codes, values = _codes(level_text(column, name))
            if self.hash_bits is not None:
                hashed = np.array([bucket(name, v, self.hash_bits) for v in values]).reshape(-1, 2)
                entries.append((hashed[codes, 0].astype(np.int64), hashed[codes, 1]))
                continue
            assert self.levels is not None
            index = {level: k for k, level in enumerate(self.levels[j])}
            position = np.array([index.get(v, -1) for v in values], dtype=np.int64)[codes]
            known = position >= 0
            unseen |= ~known
            entries.append((offset + np.maximum(position, 0), known.astype(np.float64)))
            offset += len(self.levels[j])
        return entries, unseen

    def encode(self, raw: Sequence[Any], out: np.ndarray) -> int:
        """Write the categorical part of the design for the columns ``raw`` (one per
        categorical column, in order) into ``out`` (n, :attr:`width`); return how many rows
        hold a level unseen at fit time (their columns of that variable stay zero)."""
        out[:] = 0.0
        entries, unseen = self._entries(raw)
        rows = np.arange(out.shape[0])
        for columns, values in entries:
            np.add.at(out, (rows, columns), values)  # hashed values may collide: they add up
        return int(unseen.sum())

    def sparse_design(self, raw: Sequence[Any], intercept: bool = True
                      ) -> tuple[Any, np.ndarray, int]:
        """The sparse design (CSR, ``scipy.sparse.csr_array``) of these rows, its numeric
        columns left for the caller to write into the returned view (n, len(:attr:`numeric`),
        no copy), and the rows with a level unseen at fit time.

        Every row holds the same entries, in order: the numeric values, one entry per
        categorical column (0 for an unseen level; where hashed values of two columns share a
        bucket, their sum in the first and 0 in the second), the intercept's 1. So the CSR
        arrays are (n, entries) matrices and a column of them is a strided view; explicit
        zeros add nothing to any product."""
        from scipy import sparse

        entries, unseen = self._entries(raw)
        n, q = unseen.size, len(self.numeric)
        width = q + len(entries) + int(intercept)
        # 32-bit indices where they fit (scipy keeps one type for both index arrays)
        index_type = np.int32 if max(n * width, len(self) + 1) < 2**31 else np.int64
        data = np.empty((n, width))
        indices = np.empty((n, width), dtype=index_type)
        indices[:, :q] = np.arange(q)
        for j, (columns, values) in enumerate(entries):
            indices[:, q + j], data[:, q + j] = q + columns, values
            for earlier in range(q, q + j):  # a shared bucket: one entry holds the sum
                shared = indices[:, earlier] == indices[:, q + j]
                data[shared, earlier] += data[shared, q + j]
                data[shared, q + j] = 0.0
        if intercept:
            indices[:, -1], data[:, -1] = len(self), 1.0
        indptr = np.arange(0, n * width + 1, width, dtype=index_type)
        matrix = sparse.csr_array((data.reshape(-1), indices.reshape(-1), indptr),
                                  shape=(n, len(self) + int(intercept)))
        return matrix, data[:, :q], int(unseen.sum())

    def design(self, numeric: np.ndarray, raw: Sequence[Any], intercept: bool = True
               ) -> tuple[Any, int]:
        """:meth:`sparse_design` with the ``numeric`` columns (n, len(:attr:`numeric`))
        written in; and the rows with a level unseen at fit time."""
        matrix, view, unseen = self.sparse_design(raw, intercept)
        view[:] = numeric
        return matrix, unseen

    def to_dict(self) -> dict:
        """The encoding's JSON form (the policy file's ``"encoding"``)."""
        spec: dict = {"numeric": list(self.numeric), "categorical": list(self.categorical)}
        if self.hash_bits is not None:
            spec["hash"] = {"function": "blake2b-64", "bits": self.hash_bits}
        else:
            assert self.levels is not None
            spec["levels"] = [list(column) for column in self.levels]
        return spec

    @classmethod
    def from_dict(cls, spec: Any, names: list[str]) -> Features:
        """The encoding of a policy file whose ``features`` are ``names``."""
        try:
            numeric, categorical = list(spec["numeric"]), list(spec["categorical"])
            if "hash" in spec:
                if spec["hash"].get("function") != "blake2b-64":
                    raise PolicyFileError("'encoding': the hash function must be blake2b-64")
                features = cls(numeric, categorical, hash_bits=int(spec["hash"]["bits"]))
            else:
                features = cls(numeric, categorical, levels=spec["levels"])
        except (KeyError, TypeError, ValueError, ParameterError, AttributeError):
            raise PolicyFileError("'encoding' must hold 'numeric', 'categorical' and either "
                                  "'levels' or 'hash'") from None
        if list(features) != names:
            raise PolicyFileError("'encoding' does not make the policy's 'features'")
        return features


@dataclass(frozen=True)
class Encoding:
    """Categorical columns asked for before their levels are known: a reader resolves it into
    :class:`Features` (``numeric`` None: the x_* columns that are not categorical)."""

    categorical: tuple[str, ...]
    numeric: tuple[str, ...] | None = None
    hash_bits: int | None = None
    max_levels: int = MAX_LEVELS
    #: whether the design is sparse (see :attr:`Features.sparse`); None: by its width
    sparse: bool | None = None

    def __post_init__(self):
        if not self.categorical:
            raise ParameterError("categorical: name at least one column")
        if self.hash_bits is not None and not (isinstance(self.hash_bits, int)
                                               and 1 <= self.hash_bits <= MAX_HASH_BITS):
            raise ParameterError(f"hash_bits = {self.hash_bits!r}: must be {HASH_BITS_RULE}")
        if not (isinstance(self.max_levels, int) and self.max_levels >= 1):
            raise ParameterError(f"max_levels = {self.max_levels!r}: must be an integer >= 1")
        if self.numeric is not None and set(self.numeric) & set(self.categorical):
            raise ParameterError("a column is both a numeric feature and categorical")

    @property
    def needs_levels(self) -> bool:
        return self.hash_bits is None

    def numeric_in(self, columns: Iterable[str]) -> tuple[str, ...]:
        if self.numeric is not None:
            return self.numeric
        return tuple(c for c in columns if isinstance(c, str) and c.startswith("x_")
                     and c not in self.categorical)

    def resolved(self, columns: Iterable[str], levels: Sequence[Iterable[str]] | None = None
                 ) -> Features:
        """The features of a table with these ``columns`` and, one-hot, the ``levels`` each
        categorical column holds (from :func:`levels_in`, added over pieces)."""
        numeric = self.numeric_in(columns)
        if self.hash_bits is not None:
            return Features(numeric, self.categorical, hash_bits=self.hash_bits,
                            sparse=self.sparse)
        assert levels is not None, "one-hot needs the levels"
        return Features(numeric, self.categorical, levels=[sorted(found) for found in levels],
                        sparse=self.sparse)

    def check_levels(self, levels: Sequence[set], at_least: bool = False) -> None:
        for name, found in zip(self.categorical, levels):
            if len(found) > self.max_levels:
                count = f"at least {len(found):,}" if at_least else f"{len(found):,}"
                raise ParameterError(f"column {name!r}: {count} levels, more than "
                                     f"max_levels = {self.max_levels:,}: hash it instead "
                                     "(--hash-bits B) or raise --max-levels")


def feature_spec(features: Sequence[str] | None, categorical: Sequence[str],
                 hash_bits: int | None, max_levels: int, init: Any = None
                 ) -> Sequence[str] | Features | Encoding | None:
    """What a log's features are, as fit and the command line read them: ``features`` (None:
    the x_* columns); with ``categorical`` columns an :class:`Encoding` to learn, the
    categorical ones among ``features`` read as levels and the others as numbers; else, with
    an ``init`` policy that has an encoding, that encoding."""
    if categorical:
        numeric = (None if features is None else
                   tuple(f for f in features if f not in categorical))
        return Encoding(tuple(categorical), numeric, hash_bits, max_levels)
    if init is not None and isinstance(init.features, Features):
        return init.features  # its encoding, applied to this log
    return features


def levels_in(encoding: Encoding, table: Any, check: bool = True) -> list[set]:
    """The distinct values' texts of each categorical column of an Arrow table (or a mapping
    of names to columns), checked against ``max_levels`` (unless a piece's, counted whole by
    :func:`added_levels`)."""
    found = [set(_codes(level_text(table[name], name))[1]) for name in encoding.categorical]
    if check:
        encoding.check_levels(found)
    return found


def added_levels(encoding: Encoding, parts: Iterable[Sequence[set]]) -> list[set]:
    """The union of pieces' :func:`levels_in`, checked against ``max_levels`` over the whole
    log, as in memory. Only a column far beyond the limit (16 times it, so that its levels
    never fill memory) is refused before the last piece, as having at least that many."""
    total: list[set] = [set() for _ in encoding.categorical]
    for part in parts:
        for found, more in zip(total, part):
            found |= more
        if any(len(found) > 16 * encoding.max_levels for found in total):
            encoding.check_levels(total, at_least=True)
    encoding.check_levels(total)
    return total


def note_unseen(unseen: int, rows: int) -> None:
    """The one-line note for rows whose categorical level the policy never saw."""
    import logging

    logging.getLogger("ipower_cvx").warning(
        "%d of %d rows hold a categorical level unseen at fit time: their one-hot columns of "
        "that variable are 0", unseen, rows)


def raw_columns(features: Any) -> Any:
    """The raw columns a ``features`` argument reads (None: the x_* default)."""
    if isinstance(features, Features):
        return features.columns
    if isinstance(features, Encoding):
        return None if features.numeric is None else features.numeric + features.categorical
    return features


def element(name: str) -> tuple[str, int] | None:
    """A design column that is one element of a list column, ``C[k]`` (a softmax's offset
    logits, one per action): (C, k); None for a plain column."""
    if not name.endswith("]") or "[" not in name:
        return None
    column, _, index = name[:-1].rpartition("[")
    return (column, int(index)) if column and index.isdigit() else None


def stored_columns(names: Iterable[str]) -> list[str]:
    """The columns a reader asks the file for, to give ``names``: a list column for its
    elements, once."""
    out: list[str] = []
    for name in names:
        part = element(name)
        stored = name if part is None else part[0]
        if stored not in out:
            out.append(stored)
    return out


def expand_lists(table: Any, names: Iterable[str] | None, drop: bool = True) -> Any:
    """``table`` (an Arrow table or record batch) with a float64 column for each element
    ``C[k]`` among ``names`` that it lacks, from its list column C (then dropped, unless not
    ``drop``): every list must hold as many numbers as the elements named (a missing list, or
    one of another length, is a LogValidationError naming its first row)."""
    if isinstance(names, (Features, Encoding)):
        names = raw_columns(names)  # None: the x_* columns, no list among them
    if names is None:
        return table
    import pyarrow as pa
    import pyarrow.compute as pc

    wanted: dict[str, list[int]] = {}
    for name in names:
        part = element(name)
        if part is not None and name not in table.schema.names and part[0] in table.schema.names:
            wanted.setdefault(part[0], []).append(part[1])
    for column, indices in wanted.items():
        values = table.column(column)
        if not (pa.types.is_list(values.type) or pa.types.is_large_list(values.type)
                or pa.types.is_fixed_size_list(values.type)):
            raise LogValidationError(column, f"must be a list column (one number per "
                                     f"action), found {values.type}")
        width = max(indices) + 1
        lengths = pc.fill_null(pc.list_value_length(values), -1)
        bad = np.asarray(pc.not_equal(lengths, width).to_numpy(zero_copy_only=False))
        if bad.any():
            raise LogValidationError(column, f"every row must hold a list of {width} numbers",
                                     int(bad.sum()), int(np.flatnonzero(bad)[0]))
        for k in sorted(indices):
            try:
                item = pc.cast(pc.list_element(values, k), pa.float64())
            except pa.ArrowInvalid as exc:
                raise LogValidationError(column, f"its lists must hold numbers ({exc})") from None
            table = table.append_column(f"{column}[{k}]", item)
    if drop and wanted:
        table = table.select([c for c in table.schema.names if c not in wanted])
    return table


def present(name: str, columns: Iterable[str]) -> bool:
    """Whether a table with these ``columns`` gives the design column ``name``: it holds it,
    or (an element ``C[k]``) the list column C."""
    columns = set(columns)
    part = element(name)
    return name in columns or (part is not None and part[0] in columns)
