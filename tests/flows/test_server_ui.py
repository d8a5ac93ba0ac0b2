"""The managed server's UI flag and the flow-run link (no server needed)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from flows import server
from flows.cli import build_parser


def _state(home: Path, ui: bool | None) -> None:
    (home / "prefect").mkdir(parents=True)
    state = {"api_url": "http://127.0.0.1:4999/api", "pid": 1, "database": "sqlite"}
    if ui is not None:
        state["ui"] = ui
    (home / "prefect" / "server.json").write_text(json.dumps(state))


@pytest.mark.parametrize(("ui", "expected"), [(True, True), (False, False), (None, False)])
def test_ui_flag_of_the_managed_server(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, ui: bool | None, expected: bool
) -> None:
    monkeypatch.setenv("IVMP_HOME", str(tmp_path))
    monkeypatch.setenv("PREFECT_API_URL", "http://127.0.0.1:4999/api")
    _state(tmp_path, ui)  # None: a state file from before the UI default (started --no-ui)
    assert server.ui_enabled() is expected
    # Another server named by PREFECT_API_URL is assumed to serve its UI.
    monkeypatch.setenv("PREFECT_API_URL", "http://10.0.0.5:4200/api")
    assert server.ui_enabled() is True


def test_no_ui_option_and_link_outside_a_flow() -> None:
    args = build_parser().parse_args(["server", "start", "--no-ui"])
    assert args.no_ui is True
    assert build_parser().parse_args(["server", "start"]).no_ui is False
    assert server.flow_run_link() == {"id": None, "url": "not a Prefect flow run"}
