"""A restricted unpickler for pandas DataFrames of numeric columns (PandaSet's ``*.pkl.gz``).

Unpickling calls whatever globals the file names, so ``pickle.load`` / ``pandas.read_pickle`` on a
downloaded dataset runs code chosen by whoever wrote it. This unpickler resolves a global only if it is
on an allow-list of what a DataFrame of numeric (or object-string) columns needs: numpy array and dtype
reconstruction and pandas frame / index / block internals. Anything else (``os.system``,
``builtins.eval``, ``subprocess.Popen``, pyarrow buffer reconstruction ...) is refused before it is
imported, with an error that names the file and the global.

Module paths differ by the versions that wrote the file: the released PandaSet files (2019-2020, pandas
0.25-1.x, numpy 1.x) name ``numpy.core.multiarray`` and ``pandas.core.indexes.numeric.Int64Index``;
files written today name ``numpy._core.multiarray`` and ``pandas.Index``. Both are accepted and mapped
to what the installed pandas provides (through pandas' own class relocation table).

pandas >= 3 with pyarrow installed pickles every str column, the column NAMES included, as an
``ArrowStringArray``, which pyarrow rebuilds from raw buffers without checking them; so a frame saved by
a plain ``DataFrame.to_pickle`` today names ``pyarrow.lib._restore_array``. That one global is given
a checked stand-in: only string types are rebuilt, and the array is fully validated (offsets inside
their buffers, UTF-8) before pandas sees it, so a crafted file is a bad input, not an out-of-bounds read.
"""

from __future__ import annotations

import gzip
import io
import pickle
import types
from pathlib import Path
from typing import Any

import numpy as np

from cola_etl.schema.errors import BadInputError, MissingDependencyError

# (module, name) pairs a numeric DataFrame pickle may name, as written by pandas 0.25 - 3.x.
_PANDAS_GLOBALS = {
    ("pandas", "DataFrame"),
    ("pandas", "Index"),
    ("pandas", "RangeIndex"),
    ("pandas", "StringDtype"),
    ("pandas.core.frame", "DataFrame"),
    ("pandas.core.indexes.base", "Index"),
    ("pandas.core.indexes.base", "_new_Index"),
    ("pandas.core.indexes.range", "RangeIndex"),
    ("pandas.core.indexes.numeric", "Int64Index"),
    ("pandas.core.indexes.numeric", "UInt64Index"),
    ("pandas.core.indexes.numeric", "Float64Index"),
    ("pandas.core.internals.managers", "BlockManager"),
    ("pandas.core.internals", "BlockManager"),
    ("pandas.core.internals.blocks", "new_block"),
    ("pandas._libs.internals", "_unpickle_block"),
    ("pandas.core.arrays.string_", "StringDtype"),
    ("pandas.core.arrays.string_", "StringArray"),
    ("pandas.arrays", "StringArray"),
}
# numpy 1.x pickles name numpy.core.*, numpy 2.x numpy._core.*: both listed once, under the new name.
_NUMPY_GLOBALS = {
    ("numpy", "ndarray"),
    ("numpy", "dtype"),
    ("numpy._core.multiarray", "_reconstruct"),
    ("numpy._core.multiarray", "scalar"),
    ("numpy._core.numeric", "_frombuffer"),
}
# Protocol 0-2 pickles of new-style objects go through copyreg and spell bytes as _codecs.encode(str,
# "latin1"); slices are block placements.
_BUILTIN_GLOBALS = {
    ("copyreg", "_reconstructor"),
    ("_codecs", "encode"),
    ("builtins", "object"),
    ("builtins", "slice"),
}
# pandas >= 3 str columns (pyarrow-backed): rebuilt through the checked stand-ins of _ARROW_STANDINS.
_ARROW_GLOBALS = {
    ("pandas.arrays", "ArrowStringArray"),
    ("pandas", "NA"),  # the missing-value singleton of "string[pyarrow]" columns
    ("pandas.core.arrays.string_arrow", "ArrowStringArray"),
    ("pyarrow.lib", "type_for_alias"),
    ("pyarrow.lib", "py_buffer"),
    ("pyarrow.lib", "_restore_array"),
}
ALLOWED_GLOBALS = frozenset(_PANDAS_GLOBALS | _NUMPY_GLOBALS | _BUILTIN_GLOBALS | _ARROW_GLOBALS)
_ARROW_STRING_ALIASES = {"string", "utf8", "large_string", "large_utf8"}


def _arrow_standins(path: str | Path) -> dict[tuple[str, str], Any]:
    """Checked replacements for the pyarrow globals a pandas str column needs (see the module doc)."""
    import pyarrow as pa
    import pyarrow.lib as palib

    def type_for_alias(alias: object) -> Any:
        if alias not in _ARROW_STRING_ALIASES:
            raise BadInputError(path, f"pickle rebuilds a pyarrow {alias!r} array; only string columns "
                                      "are accepted")
        return palib.type_for_alias(alias)

    def py_buffer(data: object) -> Any:
        if not isinstance(data, (bytes, bytearray, pickle.PickleBuffer)):
            raise BadInputError(path, f"pickle wraps a {type(data).__name__} in a pyarrow buffer")
        return palib.py_buffer(data)

    def restore_array(data: object) -> Any:
        kind = data[0] if isinstance(data, tuple) and data else None
        if not isinstance(kind, pa.DataType) or not (pa.types.is_string(kind)
                                                     or pa.types.is_large_string(kind)):
            raise BadInputError(path, "pickle rebuilds a pyarrow array that is not a string column")
        try:
            array = palib._restore_array(data)
            array.validate(full=True)
        except BadInputError:
            raise
        except Exception as exc:  # noqa: BLE001 - pyarrow raises ArrowInvalid / ValueError / TypeError
            raise BadInputError(path, f"pickled pyarrow string column is malformed: {exc}") from exc
        return array

    return {("pyarrow.lib", "type_for_alias"): type_for_alias, ("pyarrow.lib", "py_buffer"): py_buffer,
            ("pyarrow.lib", "_restore_array"): restore_array}


class RefusedGlobalError(BadInputError):
    """A pickle names a global outside the allow-list; nothing from it was imported or called."""

    def __init__(self, path: str | Path, module: str, name: str) -> None:
        self.refused = f"{module}.{name}"
        super().__init__(
            path,
            f"pickle refers to the global {self.refused}, which a pandas DataFrame of numeric columns "
            "does not need; refused without importing it (the file may be malicious)",
        )


# numpy >= 2 has numpy._core (numpy.core is a deprecated alias); numpy 1.26 has only a partial _core.
_HAS_NUMPY_CORE2 = int(np.__version__.split(".")[0]) >= 2


def _canonical(module: str, name: str) -> tuple[str, str]:
    if module in ("__builtin__", "copy_reg"):  # Python 2 names of protocol 0-2 pickles
        module = {"__builtin__": "builtins", "copy_reg": "copyreg"}[module]
    if module == "numpy.core" or module.startswith("numpy.core."):
        module = "numpy._core" + module[len("numpy.core"):]
    return module, name


def _unpickler_base() -> type:
    try:
        from pandas.compat.pickle_compat import Unpickler
    except ImportError as exc:  # pandas absent or too old to have the compat unpickler
        raise MissingDependencyError("pandas", "pandaset", "reading PandaSet pickles") from exc
    return Unpickler


def _restricted_unpickler(path: str | Path) -> type:
    base = _unpickler_base()

    class RestrictedUnpickler(base):  # type: ignore[misc, valid-type]
        def find_class(self, module: str, name: str) -> Any:
            canonical = _canonical(module, name)
            if canonical not in ALLOWED_GLOBALS:
                raise RefusedGlobalError(path, module, name)
            if canonical[0] == "pyarrow.lib":
                return _arrow_standins(path)[canonical]
            module_name, global_name = canonical
            if module_name.startswith("numpy._core") and not _HAS_NUMPY_CORE2:
                module_name = "numpy.core" + module_name[len("numpy._core"):]
            return super().find_class(module_name, global_name)

        def persistent_load(self, pid: Any) -> Any:
            raise BadInputError(path, "pickle uses persistent ids, which a DataFrame pickle never does")

    return RestrictedUnpickler


def load_dataframe(path: str | Path, data: bytes | None = None) -> Any:
    """Load a (gzip) pickled pandas DataFrame from ``path`` through the allow-list.

    ``data`` may hold the file's bytes already read. Raises ``RefusedGlobalError`` for a global outside
    the allow-list and ``BadInputError`` for anything that is not a readable DataFrame pickle.
    """
    raw = Path(path).read_bytes() if data is None else data
    if raw[:2] == b"\x1f\x8b":
        try:
            raw = gzip.decompress(raw)
        except (OSError, EOFError) as exc:
            raise BadInputError(path, f"not a readable gzip file: {exc}") from exc
    unpickler = _restricted_unpickler(path)(io.BytesIO(raw))
    try:
        obj = unpickler.load()
    except BadInputError:
        raise
    except Exception as exc:  # noqa: BLE001 - any failure of a malformed pickle is a bad input
        raise BadInputError(path, f"not a readable pandas pickle: {type(exc).__name__}: {exc}") from exc
    import pandas as pd

    if not isinstance(obj, pd.DataFrame):
        raise BadInputError(path, f"pickle holds a {type(obj).__name__}, expected a pandas DataFrame")
    return obj


class LegacyPickler(pickle._Pickler):  # type: ignore[name-defined, misc]
    """Writes globals under the module paths numpy 1.x / pandas 1.x used (the released files' names).

    The native PandaSet writer uses it so test trees carry the same global names as the 2019-2020
    release (``numpy.core.multiarray._reconstruct``, ``pandas.core.frame.DataFrame``, ...).
    """

    RENAMES = {
        ("numpy._core.multiarray", "_reconstruct"): ("numpy.core.multiarray", "_reconstruct"),
        ("numpy._core.numeric", "_frombuffer"): ("numpy.core.numeric", "_frombuffer"),
        ("pandas", "DataFrame"): ("pandas.core.frame", "DataFrame"),
        ("pandas", "RangeIndex"): ("pandas.core.indexes.range", "RangeIndex"),
        ("pandas", "Index"): ("pandas.core.indexes.base", "Index"),
    }

    def save_global(self, obj: Any, name: str | None = None) -> None:
        qualname = name or getattr(obj, "__qualname__", None)
        key = (pickle.whichmodule(obj, qualname), qualname)
        if key in self.RENAMES:
            old_module, old_name = self.RENAMES[key]
            self.write(pickle.GLOBAL + f"{old_module}\n{old_name}\n".encode())
            self.memoize(obj)
            return
        super().save_global(obj, name)

    # The pure-Python pickler's type table holds the base save_global for functions: route them here.
    dispatch = pickle._Pickler.dispatch.copy()  # type: ignore[attr-defined]
    dispatch[types.FunctionType] = save_global


def dumps_legacy(obj: Any, protocol: int = 4) -> bytes:
    """Pickle ``obj`` naming the globals as pandas 1.x / numpy 1.x files do."""
    buffer = io.BytesIO()
    LegacyPickler(buffer, protocol=protocol).dump(obj)
    return buffer.getvalue()
