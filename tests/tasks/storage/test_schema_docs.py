"""docs/tables.md is generated from tasks/storage/schemas.py and must match it (no drifting docs)."""

from __future__ import annotations

from pathlib import Path

from tasks.storage.schema_docs import tables_markdown
from tasks.storage.schemas import TABLES

DOC = Path(__file__).resolve().parents[3] / "docs" / "tables.md"


def test_tables_page_matches_the_schemas() -> None:
    assert DOC.read_text() == tables_markdown(), (
        "docs/tables.md is stale: run `.venv/bin/python -m tasks.storage.schema_docs > docs/tables.md`"
    )


def test_every_table_and_column_is_on_the_page() -> None:
    page = DOC.read_text()
    for schema in TABLES.values():
        assert f"`{schema.name}.parquet` (version {schema.version})" in page
        for col in schema.columns:
            assert f"| `{col.name}` |" in page
