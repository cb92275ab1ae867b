"""Label sets at read time: which column a scan's ``segment`` comes from and the lookup that makes it.

``cola7`` is stored (the ``coarse`` column) and needs no label map; ``cola5`` is a merge of COLA-7
(label_sets.toml), so it is read from ``coarse`` too. Every other set is a lookup table from the fine
``label`` column built by :func:`cola_etl.schema.labels.label_set_table` over the maps of the chosen
sources. Each source's map is the packaged map its shards name in ``label_map_version``
(``dataset:version:digest:policy``), or one the caller passes (a ParisLuco3D map bound to its
release's ids, a user's map for MCAP / LAS); a build made with another revision of a map is refused
rather than relabelled with a map it was not built with. A source converted without labels (digest
``none``: an MCAP recording without a label field) is ignore throughout in every set.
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
CARRIED_SET = "cola5"  # a merge of the stored COLA-7: read from the coarse column


NO_MAP_DIGEST = "none"


def map_of_version(label_map_version: str, where: str, given: LabelMap | None = None) -> LabelMap:
    """The label map a shard's ``label_map_version`` names (``given``, else the packaged one), checked to
    be the very revision the shard was built with."""
    parts = label_map_version.split(":")
    if len(parts) != 4:
        raise LabelMapError(f"{where}: label_map_version {label_map_version!r} is not "
                            "'dataset:version:digest:policy'")
    dataset, version, digest, policy = parts
    if given is None and digest == NO_MAP_DIGEST:
        return LabelMap(dataset=dataset, version=version, source="converted without labels", classes=(),
                        policy=policy, digest=NO_MAP_DIGEST)
    advice = ("read the stored sets (label_set='cola7' or 'cola5'), pass the map it was built with "
              "(ColaDataset(label_maps={DATASET: LabelMap})), or rebuild the dataset")
    if given is None:
        try:
            given = load_label_map(dataset, policy)
        except LabelMapError as exc:
            raise LabelMapError(f"{where}: built with label map {label_map_version!r}, which this cola-etl "
                                f"does not package ({exc}); {advice}") from exc
    if given.label_map_version != label_map_version:
        raise LabelMapError(
            f"{where}: built with label map {label_map_version!r} but the map at hand is "
            f"{given.label_map_version!r}; {advice}")
    return given


def _cola7_to_cola5() -> np.ndarray | None:
    """COLA-7 id -> COLA-5 id (uint8 table over 0..255, 255 stays ignore), or None if not a function."""
    sets = label_sets()
    cola7, cola5 = sets["cola7"], sets[CARRIED_SET]
    table = np.full(256, IGNORE, dtype=np.int64)
    for c9 in sets["cola9"].classes:
        a, b = cola7.id_of(c9), cola5.id_of(c9)
        if table[a] not in (IGNORE, b):
            return None
        table[a] = b
    return table


class ReadLabels:
    """One label set over the chosen sources: ``segment(source, values)`` gives int64 ids.

    ``ignore_index`` replaces the set's ignore id 255 in the output (Pointcept's default is -1).
    For ``multihead`` the head of a scan is its source id and ``class_names`` is one tuple per head.
    """

    def __init__(self, set_name: str, sources: Sequence[str], label_map_versions: Mapping[str, str],
                 ignore_index: int = IGNORE, where: str = "",
                 label_maps: Mapping[str, LabelMap] | None = None) -> None:
        if set_name not in LABEL_SET_NAMES:
            raise LabelMapError(f"label set {set_name!r} is not one of {', '.join(LABEL_SET_NAMES)}")
        self.set_name = set_name
        self.ignore_index = int(ignore_index)
        self.sources = tuple(sources)
        self._coarse_table = None
        if set_name == STORED_SET or (set_name == CARRIED_SET and _cola7_to_cola5() is not None):
            self.column = "coarse"
            self._coarse_table = None if set_name == STORED_SET else _cola7_to_cola5()
            if self._coarse_table is not None:
                self._coarse_table[IGNORE] = self.ignore_index
            self.class_names: tuple = label_sets()[set_name].classes
            return
        self.column = "label"
        given = dict(label_maps or {})
        maps = [map_of_version(label_map_versions[s], f"{where}/scans/dataset={s}",
                               given.get(s, given.get(label_map_versions[s].split(":")[0])))
                for s in self.sources]
        # Sources that share a map (a dataset and its emulated variants) share one label space; a source
        # without labels takes no part in the vocabulary (it would empty the intersection).
        unique: dict[str, LabelMap] = {}
        for m in maps:
            if m.classes:
                unique.setdefault(m.label_map_version, m)
        table = label_set_table(list(unique.values()), set_name) if unique else None
        position = {v: k for k, v in enumerate(unique)}
        self._luts = []
        for m in maps:
            if not m.classes or set_name == "multihead":  # multihead: each head its own compact ids
                self._luts.append(label_set_table([m], set_name).luts[0])
            else:
                self._luts.append(table.luts[position[m.label_map_version]])
        if set_name == "multihead":
            self.class_names = tuple(t.class_names for t in self._luts)
        else:
            self.class_names = table.class_names if table is not None else ()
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

    def segment(self, source: int, values: np.ndarray, path: str = "", out: np.ndarray | None = None
                ) -> np.ndarray:
        """The int64 ``segment`` ids of one scan from its ``coarse`` or ``label`` column values
        (written into ``out`` when given)."""
        if out is None:
            out = np.empty(values.shape[0], dtype=np.int64)
        if self._coarse_table is not None:
            return np.take(self._coarse_table, values, out=out)
        if self.column == "coarse":
            out[...] = values
            if self.ignore_index != IGNORE:
                out[values == IGNORE] = self.ignore_index
            return out
        offset, lut = self._fast[source]
        if values.size == 0:
            return out
        if values.min() < offset or values.max() - offset >= lut.size:
            self._luts[source].remap(values, path)  # raises UnknownLabelError naming every unknown id
        np.take(lut, values - offset if offset else values, out=out)
        if (out == _UNKNOWN).any():
            self._luts[source].remap(values, path)
        return out
