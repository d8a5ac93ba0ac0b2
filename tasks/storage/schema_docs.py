"""The stage tables as a Markdown reference (`docs/tables.md`), generated from `tasks.storage.schemas`.

The schemas are declared once, in code; this page is derived from them so that the repository's
own documentation cannot drift from what the store holds (`tests/tasks/storage/test_schema_docs.py`
compares the committed page with a fresh rendering). Regenerate after changing a schema:

    .venv/bin/python -m tasks.storage.schema_docs > docs/tables.md
"""

from __future__ import annotations

from tasks.storage.schemas import TABLES, TableSchema

_HEADER = """# Stage tables

Every Parquet table of the stage store, generated from `tasks/storage/schemas.py` by
`python -m tasks.storage.schema_docs` (do not edit by hand). Units are in the column names; a table's
schema version is stored in its Parquet metadata (`ivmp_schema_version`) and checked by every
reader. Which stage writes which table: [`architecture.md`](architecture.md); the promises outside
tools may rely on: [`contracts.md`](contracts.md).
"""


def _table_markdown(schema: TableSchema) -> str:
    lines = [f"## `{schema.name}.parquet` (version {schema.version})", ""]
    if schema.description:
        lines += [schema.description[:1].upper() + schema.description[1:] + ".", ""]
    if schema.allow_extra:
        lines += ["Open-ended: further columns may follow the declared ones.", ""]
    lines += ["| column | type | nullable | meaning |", "|---|---|---|---|"]
    for col in schema.columns:
        meaning = col.description.replace("|", "\\|")
        lines.append(f"| `{col.name}` | {col.type} | {'yes' if col.nullable else ''} | {meaning} |")
    return "\n".join(lines) + "\n"


def tables_markdown() -> str:
    """The whole `docs/tables.md` page, tables in declaration order."""
    return "\n".join([_HEADER, *(_table_markdown(s) for s in TABLES.values())])


if __name__ == "__main__":
    print(tables_markdown(), end="")
