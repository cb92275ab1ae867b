"""The cola-etl contract: shard columns, label sets and maps, the in-memory scan, typed errors."""

from .contract import (
    POINT_COLUMNS,
    SCAN_COLUMNS,
    SCHEMA_VERSION,
    point_schema,
    scan_schema,
    schema_fingerprint,
)
from .errors import BadInputError, ColaError, LabelMapError, UnknownLabelError
from .labels import LabelMap, label_sets, load_label_map
from .scan import Scan

__all__ = [
    "POINT_COLUMNS", "SCAN_COLUMNS", "SCHEMA_VERSION", "point_schema", "scan_schema", "schema_fingerprint",
    "BadInputError", "ColaError", "LabelMapError", "UnknownLabelError",
    "LabelMap", "label_sets", "load_label_map", "Scan",
]
