"""Point-file reader and config loader: any input gives a result or a one-line error (property
tests with hypothesis), never another exception, a hang or a non-finite coordinate."""

from __future__ import annotations

import io
import math
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from flows.config import ConfigError, load_model
from flows.run_config import PointsConfig
from ivmp_core.errors import InputError
from ivmp_core.flatness.evaluation import MAX_COORDINATE_MM
from tasks.sources.point_files import read_points_file

FAST = settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])

_cells = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True, width=64).map(repr),
    st.integers(min_value=-(10**12), max_value=10**12).map(str),
    st.sampled_from(["", "abc", "1e200", "-1e300", "true", "nan", "inf", " 1.5", '"2"']),
    st.text(alphabet="0123456789.,;-eE x\t\"'", max_size=8),
)
_names = st.sampled_from(["x", "y", "z", "X", "Y", "Z", "x_mm", "y_mm", "z_mm", "id", "panel", "q"])


def _check(df: pd.DataFrame) -> None:
    xyz = df[["x_mm", "y_mm", "z_mm"]].to_numpy()
    assert xyz.dtype == np.float64 and np.isfinite(xyz).all()
    assert (np.abs(xyz) <= MAX_COORDINATE_MM).all() and len(df) > 0


@FAST
@given(
    header=st.lists(_names, min_size=1, max_size=5),
    rows=st.lists(st.lists(_cells, min_size=0, max_size=6), max_size=6),
    sep=st.sampled_from([",", ";", "\t"]),
)
def test_any_csv_text_reads_or_is_one_line_error(header, rows, sep, tmp_path_factory) -> None:
    text = sep.join(header) + "\n" + "\n".join(sep.join(r) for r in rows)
    path = tmp_path_factory.mktemp("csv") / "p.csv"
    try:
        df = read_points_file(path, data=text.encode())
    except InputError as exc:
        assert "\n" not in str(exc) and str(path) in str(exc)
    else:
        _check(df)


@FAST
@given(data=st.binary(max_size=300), suffix=st.sampled_from([".csv", ".parquet", ".txt", ".dat"]))
def test_any_bytes_read_or_are_one_line_error(data: bytes, suffix: str) -> None:
    path = Path("arbitrary" + suffix)
    try:
        df = read_points_file(path, data=data)
    except InputError as exc:
        assert "\n" not in str(exc)
    else:
        _check(df)


_columns = st.one_of(
    st.lists(st.floats(allow_nan=True, allow_infinity=True), min_size=4, max_size=4),
    st.lists(st.integers(-(2**40), 2**40), min_size=4, max_size=4),
    st.lists(st.booleans(), min_size=4, max_size=4),
    st.lists(st.text(max_size=3), min_size=4, max_size=4),
)


@FAST
@given(x=_columns, y=_columns, z=_columns)
def test_any_parquet_columns_read_or_are_one_line_error(x, y, z) -> None:
    buf = io.BytesIO()
    pd.DataFrame({"x": x, "y": y, "z": z}).to_parquet(buf)
    try:
        df = read_points_file(Path("p.parquet"), data=buf.getvalue())
    except InputError as exc:
        assert "\n" not in str(exc)
    else:
        _check(df)
        assert not any(isinstance(v, bool) for col in (x, y, z) for v in col)


_keys = st.sampled_from(
    [
        "flatness.de_pso.w",
        "flatness.de_pso.c1",
        "flatness.de_pso.population",
        "flatness.de_pso.seed",
        "flatness.de_pso.init_halfwidth",
        "flatness.lp_tolerance_mm",
        "flatness.method",
        "report.figure_dpi",
        "report.title",
        "flatness.nope",
    ]
)
_values = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True).map(
        lambda v: "nan" if math.isnan(v) else ("inf" if v == math.inf else repr(v))
    ),
    st.integers(-(10**20), 10**20).map(str),
    st.text(alphabet='abc"[]{}=.,1 ', max_size=10),
)


@FAST
@given(sets=st.lists(st.tuples(_keys, _values), max_size=4))
def test_any_overrides_give_a_valid_config_or_one_line_error(sets) -> None:
    try:
        config = load_model(PointsConfig, None, [f"{k}={v}" for k, v in sets])
    except ConfigError as exc:
        assert "\n" not in str(exc)
        return
    for value in _numbers(config.model_dump()):
        assert math.isfinite(value)


def _numbers(obj: object):
    if isinstance(obj, dict):
        for v in obj.values():
            yield from _numbers(v)
    elif isinstance(obj, list | tuple):
        for v in obj:
            yield from _numbers(v)
    elif isinstance(obj, int | float) and not isinstance(obj, bool):
        yield float(obj)


def test_every_parameter_model_refuses_non_finite_and_huge_numbers() -> None:
    """Central bounds (ivmp_core.params): every numeric field of every default-constructible
    Params model in the packages refuses NaN, +-inf and 1e300."""
    import importlib
    import pkgutil

    from pydantic import ValidationError

    from ivmp_core.params import Params

    for pkg in ("ivmp_core", "devices", "tasks", "flows"):
        module = importlib.import_module(pkg)
        for info in pkgutil.walk_packages(module.__path__, pkg + "."):
            importlib.import_module(info.name)

    def subclasses(c: type) -> list[type]:
        return [s for sub in c.__subclasses__() for s in (sub, *subclasses(sub))]

    checked = 0
    for cls in set(subclasses(Params)):
        try:
            base = cls().model_dump()
        except ValidationError:
            continue  # has required fields; its numbers are checked where it is nested
        for name, value in base.items():
            if isinstance(value, bool) or not isinstance(value, int | float):
                continue
            for bad in (math.nan, math.inf, -math.inf, 1e300):
                with pytest.raises(ValidationError):
                    cls.model_validate({**base, name: bad})
            checked += 1
    assert checked > 150
