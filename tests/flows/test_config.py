"""Configuration: TOML + dotted overrides into strict pydantic models, one-line errors."""

from __future__ import annotations

from pathlib import Path

import pytest

from flows.config import ConfigError, apply_overrides, load_model, parse_value
from ivmp_core.params import Params


class Inner(Params):
    population: int = 40
    F: float = 0.5
    name: str = "x"


class Outer(Params):
    inner: Inner = Inner()
    flag: bool = False


@pytest.mark.parametrize(
    ("text", "value"),
    [
        ("30", 30),
        ("0.7", 0.7),
        ("true", True),
        ("[1, 2]", [1, 2]),
        ('"de-pso"', "de-pso"),
        ("de-pso", "de-pso"),
        ("1e-3", 1e-3),
    ],
)
def test_parse_value_reads_toml_literals(text: str, value: object) -> None:
    assert parse_value(text) == value


def test_overrides_apply_and_coerce(tmp_path: Path) -> None:
    cfg = tmp_path / "c.toml"
    cfg.write_text("[inner]\npopulation = 10\n")
    m = load_model(Outer, cfg, ["inner.F=0.9", "flag=true"])
    assert m.inner.population == 10 and m.inner.F == 0.9 and m.flag is True
    assert load_model(Outer).inner.population == 40  # defaults live in code


def test_override_does_not_mutate_base() -> None:
    base = {"inner": {"population": 1}}
    out = apply_overrides(base, ["inner.population=2"])
    assert base["inner"]["population"] == 1 and out["inner"]["population"] == 2


def test_unknown_key_names_key_and_file(tmp_path: Path) -> None:
    cfg = tmp_path / "c.toml"
    cfg.write_text("[inner]\npopulaton = 10\n")
    with pytest.raises(ConfigError) as e:
        load_model(Outer, cfg)
    assert str(cfg) in str(e.value) and "unknown key inner.populaton" in str(e.value)


def test_wrong_type_names_key_and_expectation() -> None:
    with pytest.raises(ConfigError) as e:
        load_model(Outer, None, ["inner.population=abc"])
    msg = str(e.value)
    assert "inner.population" in msg and "integer" in msg and "'abc'" in msg and "\n" not in msg


@pytest.mark.parametrize(
    ("sets", "expect"),
    [
        (["inner.population"], "expected key=value"),
        (["inner..F=1"], "empty key segment"),
        (["flag=true", "flag.x=1"], None),
    ],
)
def test_malformed_overrides(sets: list[str], expect: str | None) -> None:
    if expect is None:
        with pytest.raises(ConfigError, match="flag"):
            load_model(Outer, None, sets)
    else:
        with pytest.raises(ConfigError, match=expect):
            load_model(Outer, None, sets)


def test_missing_and_invalid_toml_files(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="config file not found"):
        load_model(Outer, tmp_path / "none.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("[inner\n")
    with pytest.raises(ConfigError, match="invalid TOML"):
        load_model(Outer, bad)


def test_a_quoted_number_in_a_config_is_refused_naming_the_key(tmp_path) -> None:
    from flows.config import ConfigError, load_model
    from flows.run_config import config_model

    path = tmp_path / "c.toml"
    path.write_text('[flatness.uncertainty]\ndraws = "100"\n')
    with pytest.raises(ConfigError, match=r"flatness\.uncertainty\.draws: .*'100' is text, not a"):
        load_model(config_model("points"), path)
    path.write_text("[flatness.uncertainty]\ndraws = 100\n")
    assert load_model(config_model("points"), path).flatness.uncertainty.draws == 100


def test_a_designed_plan_self_calibrates_distortion_unless_told_otherwise() -> None:
    """`adjust.refine_distortion` unset: on for a plan designed to a target, off for the
    paper's plan; an explicit value stays. The resolved config (run.json) says which, and the
    plan's prediction models the same adjustment."""
    from flows.inspection_config import InspectionConfig, plan_params

    paper = InspectionConfig().resolved()
    designed = InspectionConfig.model_validate({"plan": {"target_flatness_u_mm": 0.003}})
    told = designed.model_copy(
        update={"adjust": designed.adjust.model_copy(update={"refine_distortion": False})}
    )
    assert paper.adjust.refine_distortion is False
    assert designed.resolved().adjust.refine_distortion is True
    assert told.resolved().adjust.refine_distortion is False
    assert designed.resolved().adjust.params().refine_distortion is True
    assert plan_params(designed.resolved()).predict.free_distortion is True
    assert plan_params(paper).predict.free_distortion is False
