"""The DuckDB catalog: versioned schema migrations, one writer at a time, read-only queries."""

from catalog.db import Catalog, CatalogLocked, ReadOnlyViolation, ScoreRejected

__all__ = ["Catalog", "CatalogLocked", "ReadOnlyViolation", "ScoreRejected"]
