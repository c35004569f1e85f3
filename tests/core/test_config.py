"""The config machinery: tagged unions name their member, so an error names the right keys;
untagged tables (data written before the tags) still read as the one member they fit."""

import dataclasses

import pytest

from warp_dmpc.control.adaptive import DynamicInversionConfig
from warp_dmpc.control.cascade import CascadeConfig
from warp_dmpc.control.computed_torque import ComputedTorqueConfig
from warp_dmpc.core.config import ConfigError, dumps_toml, from_dict, to_dict
from warp_dmpc.jobs.generate import GenerateConfig


@pytest.mark.parametrize("controller", [ComputedTorqueConfig(kp=100.0), DynamicInversionConfig(lam=5.0),
                                        CascadeConfig(reset_radius=0.5)])
def test_a_tagged_union_round_trips_through_toml(controller):
    import tomllib

    config = GenerateConfig(controller=controller)
    data = tomllib.loads(dumps_toml(to_dict(config)))
    assert data["controller"]["kind"] == controller.kind
    assert from_dict(GenerateConfig, data) == config


def test_errors_name_the_member_the_kind_names():
    with pytest.raises(ConfigError, match=r"^gen.controller.reset_radus: unknown key; expected one of cost, "
                                          r"euler_velocities, gauss_newton, inner, .*reset_radius"):
        from_dict(GenerateConfig, {"controller": {"kind": "cascade", "reset_radus": 1.0}}, "gen")
    with pytest.raises(ConfigError, match=r"^gen.controller.kind: unknown 'mpc'; expected one of 'computed-torque', "
                                          r"'adaptive', 'cascade'"):
        from_dict(GenerateConfig, {"controller": {"kind": "mpc"}}, "gen")
    with pytest.raises(ConfigError, match="gen.controller.kind: expected 'cascade', got 'adaptive'"):
        from_dict(CascadeConfig, {"kind": "adaptive"}, "gen.controller")
    with pytest.raises(ConfigError, match=r"gen.controller: give kind = one of .* \(no kind has every key of "
                                          r"reset_radus\)"):
        from_dict(GenerateConfig, {"controller": {"reset_radus": 1.0}}, "gen")


def test_an_untagged_table_reads_as_the_member_it_fits():
    """Datasets and checkpoints written before the tags hold untagged controller tables."""
    old = {k: v for k, v in to_dict(CascadeConfig(reset_radius=0.25)).items() if k != "kind"}
    assert from_dict(GenerateConfig, {"controller": old}).controller == CascadeConfig(reset_radius=0.25)
    assert from_dict(GenerateConfig, {"controller": {"kp": 3.0}}).controller == ComputedTorqueConfig(kp=3.0)
    with pytest.raises(ConfigError, match="give kind"):  # fits every member: which one is not guessed
        from_dict(GenerateConfig, {"controller": {}})


def test_validate_names_where_the_value_is():
    bad = dataclasses.replace(GenerateConfig(), controller=CascadeConfig(reset_radius=-1.0))
    with pytest.raises(ConfigError, match=r"^gen.controller.reset_radius: must be positive"):
        bad.validate("gen")
    with pytest.raises(ConfigError, match=r"^controller.reset_radius"):
        bad.validate()
