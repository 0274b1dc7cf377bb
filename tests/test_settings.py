"""One key=value parser and coercer for --set, training TOML files, perturbation specs and presets."""

import pytest

from cranebench.perturbations import PerturbationError, parse_spec
from cranebench.settings import coerce, split_pair
from cranebench.training import TrainConfig, config_with_overrides


@pytest.mark.parametrize("value, default, want", [
    ("TRUE", False, True), (True, False, True), ("3", 0, 3), ("3.0", 0, 3), ("1e6", 0, 1_000_000), (4.0, 0, 4),
    ("0.25", 0.0, 0.25), ("32, 32", (1,), (32, 32)), ([64, 64], (1,), (64, 64)), (5, "", "5"),
])
def test_a_value_takes_its_fields_type(value, default, want):
    got = coerce(value, default)
    assert got == want and type(got) is type(want)


@pytest.mark.parametrize("value, default", [("yes", False), (1, False), ("3.5", 0), (3.5, 0), ("inf", 0), ("x", 0.0)])
def test_a_value_of_another_type_is_refused(value, default):
    with pytest.raises(ValueError):
        coerce(value, default)


def test_training_settings_and_perturbation_specs_coerce_alike(tmp_path):
    assert split_pair(" steps = 1e6 ") == ("steps", "1e6")
    assert config_with_overrides(TrainConfig(), sets=["steps=1e6"]).steps == 1_000_000
    assert parse_spec("action-delay:decisions=1e0")[0].decisions == 1
    path = tmp_path / "ppo.toml"
    path.write_text("n_steps = 3.5\n")  # was truncated to 3
    with pytest.raises(ValueError, match="training setting n_steps must be a int, got 3.5"):
        config_with_overrides(TrainConfig(), path)
    with pytest.raises(PerturbationError, match="decisions must be a whole number, got 'inf'"):
        parse_spec("action-delay:decisions=inf")  # was an OverflowError
