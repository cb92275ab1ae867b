"""Label maps as data, compiled to lookup tables.

Each dataset has one TOML file in ``label_maps/`` listing its fine classes: id, name, COLA-9 class,
shared vocabulary name and whether the paper or this project placed it. The coarse sets (COLA-9/7/5)
are declared in ``label_sets.toml``. Everything else (COLA-7 per point, union, intersection, paper
policy) is derived here as numpy lookup tables, so a remap is one indexing operation per scan.

The fine id ``-1`` means "no label" (an unlabelled scan, a KITTI-360 point the transfer did not reach)
and maps to ignore in every set. Any other id absent from the map is an error, never a silent 0.
"""

from __future__ import annotations

import hashlib
import tomllib
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from functools import cache
from importlib import resources
from pathlib import Path

import numpy as np

from .errors import LabelMapError, UnknownLabelError

IGNORE = 255
NO_LABEL = -1
POLICIES = ("default", "paper")
ORIGINS = ("paper", "extension")
STORED_SET = "cola7"


@dataclass(frozen=True)
class LabelSet:
    """A coarse label set: class names in id order and the merge from COLA-9."""

    name: str
    classes: tuple[str, ...]
    from_cola9: Mapping[str, str]

    def id_of(self, cola9_class: str) -> int:
        if cola9_class == "ignore":
            return IGNORE
        return self.classes.index(self.from_cola9[cola9_class])


@cache
def label_sets() -> dict[str, LabelSet]:
    """The coarse sets declared in label_sets.toml, keyed by name (cola9, cola7, cola5)."""
    raw = tomllib.loads(resources.files(__package__).joinpath("label_sets.toml").read_text())
    cola9 = tuple(raw["cola9"]["classes"])
    sets = {"cola9": LabelSet("cola9", cola9, {c: c for c in cola9})}
    for name in ("cola7", "cola5"):
        merge = raw[name]["from_cola9"]
        classes = tuple(raw[name]["classes"])
        if set(merge) != set(cola9) or not set(merge.values()) <= set(classes):
            raise LabelMapError(f"label_sets.toml: [{name}] must merge every COLA-9 class into its classes")
        sets[name] = LabelSet(name, classes, dict(merge))
    return sets


@dataclass(frozen=True)
class FineClass:
    id: int
    name: str
    cola9: str
    origin: str
    shared: str = ""
    why: str = ""


def _normalise_name(name: str) -> str:
    return "".join(ch for ch in name.lower() if ch.isalnum())


@dataclass(frozen=True)
class LabelMap:
    """One dataset's fine classes and the lookup tables derived from them."""

    dataset: str
    version: str
    source: str
    classes: tuple[FineClass, ...]
    policy: str = "default"
    origin_file: str = ""
    digest: str = ""
    _tables: dict = field(default_factory=dict, compare=False, repr=False)

    @property
    def label_map_version(self) -> str:
        """What the shards record: dataset, map version, content digest and policy."""
        return f"{self.dataset}:{self.version}:{self.digest}:{self.policy}"

    def cola9_of(self, cls: FineClass) -> str:
        if self.policy == "paper" and cls.origin == "extension":
            return "ignore"
        return cls.cola9

    def by_id(self) -> dict[int, FineClass]:
        return {c.id: c for c in self.classes}

    def table(self, set_name: str) -> tuple[int, np.ndarray, np.ndarray]:
        """(offset, lut, known): ``lut[fine - offset]`` is the class id in ``set_name``."""
        cached = self._tables.get(set_name)
        if cached is not None:
            return cached
        target = label_sets()[set_name]
        ids = [c.id for c in self.classes] + [NO_LABEL]
        offset = min(ids)
        size = max(ids) - offset + 1
        lut = np.full(size, IGNORE, dtype=np.uint8)
        known = np.zeros(size, dtype=bool)
        known[NO_LABEL - offset] = True
        for c in self.classes:
            lut[c.id - offset] = target.id_of(self.cola9_of(c))
            known[c.id - offset] = True
        self._tables[set_name] = (offset, lut, known)
        return offset, lut, known

    def remap(self, fine: np.ndarray, set_name: str = STORED_SET, path: str | Path = "") -> np.ndarray:
        """Fine ids -> ``set_name`` ids (uint8, 255 = ignore); unknown ids raise, naming all of them."""
        offset, lut, known = self.table(set_name)
        index = fine.astype(np.int64, copy=False) - offset
        inside = (index >= 0) & (index < lut.size)
        clipped = np.where(inside, index, 0)
        good = inside & known[clipped]
        if not good.all():
            raise UnknownLabelError(path or "<array>", self.dataset, np.unique(fine[~good]).tolist())
        return lut[clipped]

    def with_release_ids(self, id_to_name: Mapping[int, str], path: str | Path) -> LabelMap:
        """Bind a name-keyed map (ParisLuco3D) to the ids a release's own table gives its names.

        Names match ignoring case and punctuation. A name the map does not know is an error listing
        the known names; an unlabeled / noise name of the release maps to ignore.
        """
        by_name = {_normalise_name(c.name): c for c in self.classes}
        bound, unknown = [], []
        for fine_id, name in sorted(id_to_name.items()):
            key = _normalise_name(name)
            if key in by_name:
                c = by_name[key]
                bound.append(FineClass(int(fine_id), c.name, c.cola9, c.origin, c.shared, c.why))
            elif key in {"unlabeled", "unlabelled", "unclassified", "noise", "outlier", "void", "ignore"}:
                bound.append(FineClass(int(fine_id), name, "ignore", "paper"))
            else:
                unknown.append(name)
        if unknown:
            known = ", ".join(c.name for c in self.classes)
            raise LabelMapError(
                f"{path}: class names unknown to the {self.dataset} label map: {', '.join(unknown)}; "
                f"known names: {known}"
            )
        return LabelMap(self.dataset, self.version, self.source, tuple(bound), self.policy,
                        str(path), self.digest)

    def with_policy(self, policy: str) -> LabelMap:
        if policy not in POLICIES:
            raise LabelMapError(f"label policy {policy!r} is not one of {', '.join(POLICIES)}")
        return LabelMap(self.dataset, self.version, self.source, self.classes, policy,
                        self.origin_file, self.digest)


def parse_label_map(text: str, origin: str) -> LabelMap:
    """Parse and check one label map file's text (``origin`` names it in errors)."""
    try:
        raw = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise LabelMapError(f"{origin}: not valid TOML: {exc}") from exc
    for key in ("dataset", "version"):
        if key not in raw:
            raise LabelMapError(f"{origin}: missing top-level key {key!r}")
    cola9 = set(label_sets()["cola9"].classes) | {"ignore"}
    classes, seen = [], set()
    for n, entry in enumerate(raw.get("class", [])):
        where = f"{origin}: class #{n + 1} ({entry.get('name', '?')})"
        if "name" not in entry or "cola9" not in entry:
            raise LabelMapError(f"{where}: needs at least 'name' and 'cola9'")
        if entry["cola9"] not in cola9:
            raise LabelMapError(f"{where}: cola9 {entry['cola9']!r} is not one of {sorted(cola9)}")
        origin_tag = entry.get("origin", "paper")
        if origin_tag not in ORIGINS:
            raise LabelMapError(f"{where}: origin {origin_tag!r} is not one of {ORIGINS}")
        ids = entry.get("ids", [entry["id"]] if "id" in entry else [])
        for fine_id in ids:
            if fine_id in seen:
                raise LabelMapError(f"{where}: id {fine_id} is listed twice")
            seen.add(fine_id)
            classes.append(FineClass(int(fine_id), entry["name"], entry["cola9"], origin_tag,
                                     entry.get("shared", ""), entry.get("why", "")))
        if not ids:  # a name-keyed map (ids come from the release): keep the class with id -1 placeholder
            classes.append(FineClass(NO_LABEL, entry["name"], entry["cola9"], origin_tag,
                                     entry.get("shared", ""), entry.get("why", "")))
    digest = hashlib.sha256(text.encode()).hexdigest()[:12]
    return LabelMap(raw["dataset"], str(raw["version"]), raw.get("source", ""), tuple(classes),
                    origin_file=origin, digest=digest)


def available_label_maps() -> list[str]:
    folder = resources.files(__package__).joinpath("label_maps")
    return sorted(p.name.removesuffix(".toml") for p in folder.iterdir() if p.name.endswith(".toml"))


@cache
def _packaged(name: str) -> LabelMap:
    path = resources.files(__package__).joinpath("label_maps", f"{name}.toml")
    if not path.is_file():
        raise LabelMapError(f"no label map named {name!r}; known: {', '.join(available_label_maps())}")
    return parse_label_map(path.read_text(), f"label_maps/{name}.toml")


def load_label_map(name: str, policy: str = "default") -> LabelMap:
    """The packaged label map of a dataset (``semantickitti``, ``nuscenes``, ..., ``las``)."""
    return _packaged(name).with_policy(policy)


def load_user_label_map(path: str | Path, policy: str = "default") -> LabelMap:
    """A user's own map file (same format), e.g. for MCAP label fields or LAS classes."""
    p = Path(path)
    if not p.is_file():
        raise LabelMapError(f"{p}: label map file does not exist")
    return parse_label_map(p.read_text(), str(p)).with_policy(policy)


def shared_names(maps: Iterable[LabelMap]) -> list[set[str]]:
    """Each map's set of shared vocabulary names (classes placed in ignore do not count)."""
    return [{c.shared for c in m.classes if c.shared and m.cola9_of(c) != "ignore"} for m in maps]


def union_vocabulary(maps: Iterable[LabelMap]) -> list[str]:
    """Every shared name any of the maps has, sorted: the ``union`` label set."""
    out: set[str] = set()
    for names in shared_names(maps):
        out |= names
    return sorted(out)


def intersection_vocabulary(maps: Iterable[LabelMap]) -> list[str]:
    """The shared names all the maps have, sorted: the ``intersection`` label set."""
    sets = shared_names(maps)
    return sorted(set.intersection(*sets)) if sets else []
