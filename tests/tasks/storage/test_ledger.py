"""The nightly ledger: one record per (nightly, source run), whatever races or retries."""

from __future__ import annotations

import threading
from pathlib import Path

import pytest

from ivmp_core.errors import InputError
from tasks.storage.ledger import NightlyLedger, check_store, rerun_run_id
from tasks.storage.store import Store, StoreError


def test_racing_writers_leave_exactly_one_record(tmp_path: Path) -> None:
    ledger = NightlyLedger(Store(tmp_path), "0b6f0a8e-1c2d-4e5f-8a9b-0c1d2e3f4a5b")
    wins: list[int] = []
    barrier = threading.Barrier(8)

    def write(i: int) -> None:
        barrier.wait()
        stored, wrote = ledger.record("20261224-010203-abcdef", {"writer": i})
        if wrote:
            wins.append(i)
        assert stored["writer"] in range(8)

    threads = [threading.Thread(target=write, args=(i,)) for i in range(8)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert len(wins) == 1
    assert ledger.read("20261224-010203-abcdef") == {"writer": wins[0]}
    assert list(ledger.records()) == ["20261224-010203-abcdef"]
    assert not list(ledger.dir.glob(".*.tmp"))  # no temporary file left behind
    again, wrote = ledger.record("20261224-010203-abcdef", {"writer": 99})
    assert not wrote and again == {"writer": wins[0]}


def test_summary_is_not_a_record_and_bad_records_are_named(tmp_path: Path) -> None:
    ledger = NightlyLedger(Store(tmp_path), "night-1")
    ledger.record("run-a", {"status": "complete"})
    ledger.write_summary({"runs": [{"parent_run": "run-a"}]})
    assert list(ledger.records()) == ["run-a"]
    (ledger.dir / "run-b.json").write_text("{not json")
    with pytest.raises(StoreError, match="run-b.json: nightly record unreadable"):
        ledger.records()
    with pytest.raises(StoreError, match="invalid run id"):
        NightlyLedger(Store(tmp_path), "../escape")


def test_rerun_run_id_is_stable_per_pair_and_sorts_by_time() -> None:
    a = rerun_run_id("night-1", "20261224-020000", "run-a")
    assert a == rerun_run_id("night-1", "20261224-020000", "run-a")
    assert a.startswith("20261224-020000-") and len(a) == len("20261224-020000-abcdef")
    others = {rerun_run_id("night-2", "20261224-020000", "run-a")}
    others |= {rerun_run_id("night-1", "20261224-020000", f"run-{i}") for i in range(30)}
    assert a not in others and len(others) == 31


def test_check_store_refuses_a_store_this_machine_cannot_see(tmp_path: Path) -> None:
    for path in (tmp_path / "missing", Path("relative/store"), tmp_path):  # tmp_path: no runs/
        with pytest.raises(InputError, match="is not reachable from") as err:
            check_store(str(path))
        assert "\n" not in str(err.value) and str(path) in str(err.value)
    (tmp_path / "runs").mkdir()
    assert check_store(str(tmp_path)).root == tmp_path
