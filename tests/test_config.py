"""The one config rule (vlapro_envs.config.from_dict) as every policies config dataclass uses it."""

from __future__ import annotations

import doctest
import json

import pytest

import vlapro_envs.config
from vlapro_envs.config import ConfigTypeError, from_dict
from vlapro_envs.errors import ConfigError
from vlapro_envs.policies.base import PolicyConfig, PolicyConfigError
from vlapro_envs.policies.behavior_config import BehaviorVLAConfig
from vlapro_envs.policies.flow import FlowConfig
from vlapro_envs.policies.pbd import PBDConfig
from vlapro_envs.policies.stage1 import Stage1Config
from vlapro_envs.policies.train import LoRATrainConfig, TrainConfig
from vlapro_envs.policies.vbe import VBEConfig

CONFIGS = [PolicyConfig, BehaviorVLAConfig, FlowConfig, PBDConfig, Stage1Config, VBEConfig, TrainConfig, LoRATrainConfig]


@pytest.mark.parametrize("cls", CONFIGS, ids=lambda c: c.__name__)
def test_every_config_reads_back_and_refuses_unknown_keys(cls):
    cfg = cls()
    assert cls.from_dict(json.loads(json.dumps(cfg.to_dict()))) == cfg
    with pytest.raises(ConfigError, match=r"unknown keys \['bogus'\] \(allowed: \[") as ei:
        cls.from_dict({**cfg.to_dict(), "bogus": 1})
    assert ei.value.field == cls.__name__ and ei.value.value == ["bogus"]
    with pytest.raises(ConfigTypeError) as ei:
        cls.from_dict([("horizon", 1)])
    assert isinstance(ei.value, TypeError) and isinstance(ei.value, ValueError)


def test_values_are_checked_by_the_dataclass_and_nested_configs_by_the_rule():
    with pytest.raises(ConfigError, match="FlowConfig.horizon"):
        FlowConfig.from_dict({"horizon": 0})
    with pytest.raises(ConfigError, match=r"VBEConfig has unknown keys \['d_modl'\]"):
        Stage1Config.from_dict({"vbe": {"d_modl": 8}})
    assert issubclass(PolicyConfigError, ConfigError)


def test_missing_required_fields_are_named():
    from dataclasses import dataclass

    @dataclass(frozen=True)
    class Need:
        a: int
        b: int = 1

    with pytest.raises(ConfigError, match=r"lacks the required keys \['a'\]"):
        from_dict(Need, {"b": 2})
    assert from_dict(Need, {"a": 3}) == Need(3)


def test_docstring_example_runs():
    res = doctest.testmod(vlapro_envs.config)
    assert res.failed == 0 and res.attempted > 0
