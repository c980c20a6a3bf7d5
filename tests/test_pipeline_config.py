"""PipelineConfig trains memories as the paper does; instruction dropout is an ablation; track presets."""

import pytest

from vlapro_envs.experiments.pipeline import DROPOUT_ABLATION, PipelineConfig, PipelineError
from vlapro_envs.policies.train import TrainConfig
from vlapro_envs.tracks import get_track


def test_paper_recipe_by_default():
    c = PipelineConfig()
    assert c.base_lora.train.instruction_dropout == 0.0 and c.task_lora.train.instruction_dropout == 0.0
    assert c.task_lora.r >= c.base_lora.r  # a task LoRA starts from the base LoRA (init_from_base)
    assert TrainConfig().instruction_dropout == 0.0
    assert c.to_dict()["instruction_dropout"] is None


def test_dropout_ablation_row():
    c = PipelineConfig.quick()
    a = PipelineConfig(**{**c.__dict__, "instruction_dropout": DROPOUT_ABLATION})
    assert (a.base_lora.train.instruction_dropout, a.task_lora.train.instruction_dropout) == (0.3, 0.5)
    assert a.task_lora.train.steps == c.task_lora.train.steps  # nothing else changes
    assert a.to_dict()["instruction_dropout"] == [0.3, 0.5]
    for bad in ((0.3,), (0.3, 1.5), "0.3", (True, 0.0)):
        with pytest.raises(PipelineError, match="instruction_dropout must be None or two numbers"):
            PipelineConfig(instruction_dropout=bad)


def test_for_track_uses_the_curated_memories():
    t = get_track("paper")
    c = PipelineConfig.for_track("paper", quick=True)
    seen, _, mem = c.resolved()
    assert seen == list(t.seen) and mem == list(t.memories)
    assert c.episodes_seen == PipelineConfig.quick().episodes_seen
    with pytest.raises(KeyError, match="unknown track"):
        PipelineConfig.for_track("nope")
