"""Label sets at read time: which column a scan's ``segment`` comes from and the lookup that makes it.

``cola7`` is stored (the ``coarse`` column) and needs no label map. Every other set is a lookup table
from the fine ``label`` column built by :func:`cola_etl.schema.labels.label_set_table` over the maps
of the chosen sources. Each source's map is the packaged map its shards name in ``label_map_version``
(``dataset:version:digest:policy``); a build made with another revision of a map is refused rather
than relabelled with a map it was not built with.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np

from cola_etl.schema.errors import LabelMapError
from cola_etl.schema.labels import (
    IGNORE,
    LABEL_SET_NAMES,
    STORED_SET,
    LabelMap,
    label_set_table,
    label_sets,
    load_label_map,
)

_UNKNOWN = np.iinfo(np.int64).min


def map_of_version(label_map_version: str, where: str) -> LabelMap:
    """The packaged label map a shard's ``label_map_version`` names, checked to be the same revision."""
    parts = label_map_version.split(":")
    if len(parts) != 4:
        raise LabelMapError(f"{where}: label_map_version {label_map_version!r} is not "
                            "'dataset:version:digest:policy'")
    dataset, version, digest, policy = parts
    label_map = load_label_map(dataset, policy)
    if (label_map.version, label_map.digest) != (version, digest):
        raise LabelMapError(
            f"{where}: built with label map {label_map_version!r} but this cola-etl packages "
            f"{label_map.label_map_version!r}; only the stored cola7 set can be read (label_set='cola7'), "
            "or rebuild the dataset")
    return label_map


class ReadLabels:
    """One label set over the chosen sources: ``segment(source, values)`` gives int64 ids.

    ``ignore_index`` replaces the set's ignore id 255 in the output (Pointcept's default is -1).
    For ``multihead`` the head of a scan is its source id and ``class_names`` is one tuple per head.
    """

    def __init__(self, set_name: str, sources: Sequence[str], label_map_versions: Mapping[str, str],
                 ignore_index: int = IGNORE, where: str = "") -> None:
        if set_name not in LABEL_SET_NAMES:
            raise LabelMapError(f"label set {set_name!r} is not one of {', '.join(LABEL_SET_NAMES)}")
        self.set_name = set_name
        self.ignore_index = int(ignore_index)
        self.sources = tuple(sources)
        if set_name == STORED_SET:
            self.column = "coarse"
            self.class_names: tuple = label_sets()[STORED_SET].classes
            return
        self.column = "label"
        maps = [map_of_version(label_map_versions[s], f"{where}/scans/dataset={s}") for s in self.sources]
        if set_name == "fine":
            # Sources that share a map (a dataset and its emulated variants) share one label space.
            unique: dict[str, LabelMap] = {}
            for m in maps:
                unique.setdefault(m.label_map_version, m)
            table = label_set_table(list(unique.values()), set_name)
            position = {v: k for k, v in enumerate(unique)}
            self._luts = [table.luts[position[m.label_map_version]] for m in maps]
        else:
            table = label_set_table(maps, set_name)
            self._luts = list(table.luts)
        self.class_names = (tuple(t.class_names for t in self._luts) if set_name == "multihead"
                            else table.class_names)
        # int64 tables with unknown ids set to a sentinel: one np.take (2.5x faster than fancy indexing,
        # measured) both remaps and flags unknown ids.
        self._fast = []
        for t in self._luts:
            lut = t.lut.astype(np.int64)
            lut[t.lut == IGNORE] = self.ignore_index
            lut[~t.known] = _UNKNOWN
            self._fast.append((t.offset, lut))

    @property
    def num_classes(self) -> int | tuple[int, ...]:
        if self.set_name == "multihead":
            return tuple(len(names) for names in self.class_names)
        return len(self.class_names)

    def segment(self, source: int, values: np.ndarray, path: str = "") -> np.ndarray:
        """The ``segment`` ids of one scan from its ``coarse`` (cola7) or ``label`` column values."""
        if self.column == "coarse":
            out = values.astype(np.int64)
            if self.ignore_index != IGNORE:
                out[values == IGNORE] = self.ignore_index
            return out
        offset, lut = self._fast[source]
        if values.size == 0:
            return np.zeros(0, dtype=np.int64)
        if values.min() < offset or values.max() - offset >= lut.size:
            self._luts[source].remap(values, path)  # raises UnknownLabelError naming every unknown id
        out = np.take(lut, values - offset if offset else values)
        if (out == _UNKNOWN).any():
            self._luts[source].remap(values, path)
        return out
