"""The files of an imported AICON project and their identity (no Prefect: checked before a run)."""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

from ivmp_core.errors import InputError
from ivmp_core.params import Params

ROLES = ("phc", "ior", "scale")


class NetworkSource(Params):
    """Identity of an imported project: each file's content hash ('' for no `.scale`)."""

    format: str = "aicon"
    phc_sha256: str
    ior_sha256: str
    scale_sha256: str = ""


def project_files(folder: Path) -> dict[str, Path]:
    """The project's `.phc`, `.ior` and (optional) `.scale` in ``folder``: exactly one of each."""
    if not folder.is_dir():
        raise InputError(f"{folder}: not a directory (an AICON project folder is expected)")
    found: dict[str, Path] = {}
    for role in ROLES:
        files = sorted(folder.glob(f"*.{role}"))
        if len(files) > 1:
            raise InputError(
                f"{folder}: several .{role} files ({', '.join(f.name for f in files)})"
            )
        if files:
            found[role] = files[0]
        elif role != "scale":
            raise InputError(f"{folder}: no .{role} file")
    return found


def source_params(files: Mapping[str, Path]) -> NetworkSource:
    from tasks.storage.stage_files import sha256_file

    return NetworkSource(**{f"{role}_sha256": sha256_file(path) for role, path in files.items()})
