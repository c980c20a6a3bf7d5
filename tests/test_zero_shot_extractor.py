"""The zero-shot extractor (VLA-Pro eq. 3 without training): fields from the instruction, the stage from the state vector."""

from __future__ import annotations

import numpy as np
import pytest

from vlapro_envs.catalog import get_task
from vlapro_envs.errors import ConfigError
from vlapro_envs.policies.extractors import ExtractorArgumentError, ExtractorStateError, ProceduralStateExtractor
from vlapro_envs.policies.zero_shot_extractor import ZeroShotConfig, ZeroShotExtractor, compose_plan
from vlapro_envs.tracks import get_track

UNSEEN = ["block-place-behind", "block-place-left", "block-place-right", "block-push-behind", "pick-place-wall",
          "sweep", "soccer", "window-close", "plate-slide-back-side", "push-wall"]


@pytest.fixture(scope="module")
def minilm():
    pytest.importorskip("sentence_transformers")
    from vlapro_envs.memory.embedders import MiniLMEmbedder

    return MiniLMEmbedder()


def _gt(task):
    return [s.key() for s in get_task(task).procedural_states]


def _plan(instruction, emb, **kw):
    return [(s.action, s.entity_shape, s.ee_orientation, s.target_point) for s in compose_plan(instruction, emb, **kw)]


def _agrees(plan, gt):
    """Pseudo targets (resolved from the scene) stand for any direction."""
    return len(plan) == len(gt) and all(a == b or b in ("goal_direction", "detour_side")
                                        for p, g in zip(plan, gt) for a, b in zip(g, p))


@pytest.mark.parametrize("task", UNSEEN)
def test_unseen_instructions_compose_the_ground_truth_plan(minilm, task):
    assert task in get_track("paper").unseen_tasks
    spec = get_task(task)
    assert _agrees(_plan(spec.instructions[0], minilm), _gt(task)), _plan(spec.instructions[0], minilm)


@pytest.mark.parametrize("keywords", [True, False])
def test_relation_words_compose_behind_is_not_on(minilm, keywords):
    # block-place's habit ("on the blue marker") must not win for "behind the blue marker", even by the embedder alone
    behind = _plan("Pick up the block and set it down behind the blue marker.", minilm, keywords=keywords)
    on = _plan("Pick up the block and place it on the blue marker.", minilm, keywords=keywords)
    assert behind[-1][3] == "back" and on[-1][3] == "center"
    assert _plan("Pick up the puck and place it to the right of the blue marker.", minilm, keywords=keywords)[-1][3] == "right"
    assert behind[0] == ("pick", "cuboid", "vertical", "center")


def test_new_combinations_of_object_and_relation(minilm):
    # object and relation words recombined beyond any catalog task
    assert _plan("Pick up the ball and put it behind the blue marker.", minilm) == [
        ("pick", "spherical", "vertical", "center"), ("place", "spherical", "vertical", "back")]
    assert _plan("Push the plate into the hole.", minilm)[-1][1:] == ("plate", "horizontal", "inside")
    assert _plan("Put the mug to the left of the marker.", minilm)[-1] == ("place", "upright_cylindrical", "vertical", "left")


@pytest.mark.parametrize("instruction, plan", [
    # a pick clause that names where the object ends is a carry: a pick, then a place there
    ("Grasp the ball and lift it onto the shelf.", [("pick", "spherical", "vertical", "center"),
                                                   ("place", "spherical", "vertical", "top")]),
    ("Move the mug behind the blue dot by lifting it.", [("pick", "upright_cylindrical", "vertical", "center"),
                                                       ("place", "upright_cylindrical", "vertical", "back")]),
    # "it" is the object; what follows it is no new object ("sitting" is not a peg)
    ("Lift the cube and leave it resting to the left of the marker.", [("pick", "cuboid", "vertical", "center"),
                                                                      ("place", "cuboid", "vertical", "left")]),
    # the robot's own gripper is never the entity: an approach to the landmark, folded into the stage it serves
    ("Put the gripper against the ball and push it into the net.", [("push", "spherical", "horizontal", "inside")]),
    # on top of a flat marker is on it; shelve names the shelf
    ("Grab the puck and set it on top of the blue marker.", [("pick", "upright_cylindrical", "vertical", "center"),
                                                            ("place", "upright_cylindrical", "vertical", "center")]),
    ("Pick the ball up and shelve it.", [("pick", "spherical", "vertical", "center"),
                                         ("place", "spherical", "vertical", "top")]),
])
def test_clauses_compose_carries_pronouns_approaches_and_landmarks(minilm, instruction, plan):
    assert _plan(instruction, minilm) == plan


def test_goal_states_adjectives_and_table_pushes(minilm):
    # "get the window closed": the goal state names the act (as the verb "close" does); the direction from the scene
    assert _plan("Get the window closed.", minilm) == [("push", "window", "horizontal", "goal_direction")]
    # "the open drawer": an adjective after an article, not a relation; the drawer is the entity
    assert _plan("Slide the open drawer shut.", minilm)[0][:2] == ("push", "drawer")
    # a push slides on the table: "under the shelf" is where the puck ends, not a vertical target
    assert _plan("Push the puck under the shelf.", minilm) == [("push", "upright_cylindrical", "vertical", "goal_direction")]
    # a press keeps its vertical target
    assert _plan("Press the button down from the top.", minilm)[0][0] == "press"



def test_a_push_into_a_hole_sweeps_from_the_side_unless_carried(minilm):
    # recombined (no catalog instruction): a low puck, which the embedder meets from above, pushed into a hole
    assert _plan("Nudge the puck into the hole.", minilm) == [("push", "upright_cylindrical", "horizontal", "inside")]
    # the same push of a puck already picked up is a carry: it stays vertical
    assert [s[2] for s in _plan("Pick up the puck and push it into the hole.", minilm)] == ["vertical", "vertical"]
    # "brush" is a sweep word, as "sweep" is
    assert _plan("Brush the puck to the goal.", minilm)[0][2] == "horizontal"
    # a push onto a marker keeps the object's own orientation
    assert _plan("Nudge the puck onto the blue marker.", minilm)[0][2] == "vertical"

def _obs(hand, grip, obj, goal=(0.0, 0.8, 0.02)):
    o = np.zeros(39)
    o[0:3], o[3], o[4:7], o[36:39] = hand, grip, obj, goal
    return o


WRONG_INFO = {"procedural_state": {"subtask": "x", "action": "turn", "entity_shape": "dial",
                                   "ee_orientation": "horizontal", "target_point": "rim"}, "stage": 5, "success": True}


@pytest.mark.parametrize("perception", ["state", "proprio"])
def test_action_follows_the_scene_not_info(minilm, perception):
    ex = ZeroShotExtractor(minilm, perception=perception)
    assert isinstance(ex, ProceduralStateExtractor)
    ex.reset("Pick up the block and set it down behind the blue marker.")
    h = []
    assert ex(_obs((0, 0.6, 0.2), 1.0, (0, 0.6, 0.02)), WRONG_INFO, h).action == "pick"
    assert ex(_obs((0, 0.6, 0.06), 1.0, (0, 0.6, 0.02)), WRONG_INFO, h).action == "pick"      # at it, open
    assert ex(_obs((0, 0.6, 0.06), 0.4, (0, 0.6, 0.02)), WRONG_INFO, h).action == "pick"      # closed, not lifted
    z = ex(_obs((0, 0.6, 0.09), 0.4, (0, 0.6, 0.05)), WRONG_INFO, h)                           # closed and lifted
    assert z.key() == ("place", "cuboid", "vertical", "back")
    assert ex(_obs((0, 0.7, 0.2), 1.0, (0, 0.8, 0.02)), WRONG_INFO, h).action == "place"      # never goes back


def test_open_gripper_far_from_the_object_is_no_grasp(minilm):
    ex = ZeroShotExtractor(minilm)
    ex.reset("Pick up the puck and place it at the goal.")
    # the object rises (knocked) but the gripper is open and away: still the pick stage
    assert ex(_obs((0.2, 0.6, 0.2), 1.0, (0, 0.6, 0.02)), {}, []).action == "pick"
    assert ex(_obs((0.2, 0.6, 0.2), 1.0, (0, 0.6, 0.06)), {}, []).action == "pick"
    assert ex(_obs((0.2, 0.6, 0.2), 0.3, (0, 0.6, 0.06)), {}, []).action == "pick"            # closed, but not on it


def test_direction_free_relation_reads_the_goal_from_the_scene(minilm):
    ex = ZeroShotExtractor(minilm)
    ex.reset("Slide the window closed.")
    assert ex(_obs((0, 0.4, 0.2), 1.0, (0.2, 0.78, 0.2), goal=(0.0, 0.88, 0.2)), {}, []).target_point == "left"
    ex.reset("Slide the window closed.")
    assert ex(_obs((0, 0.4, 0.2), 1.0, (0.0, 0.78, 0.2), goal=(0.2, 0.88, 0.2)), {}, []).target_point == "right"


def test_wall_detour_stage_ends_when_the_object_moved(minilm):
    ex = ZeroShotExtractor(minilm)
    ex.reset("Push the puck around the wall to the goal.")
    assert len(ex.plan) == 2
    z0 = ex(_obs((0, 0.6, 0.2), 1.0, (0.04, 0.63, 0.02), goal=(0.01, 0.85, 0.02)), {}, [])
    assert z0.target_point == "left"
    z1 = ex(_obs((0, 0.67, 0.05), 0.4, (0.0, 0.67, 0.02), goal=(0.01, 0.85, 0.02)), {}, [])
    assert z1.key() == ("push", "upright_cylindrical", "vertical", "center")


def test_real_rollout_against_ground_truth(minilm):
    import gymnasium as gym

    import vlapro_envs  # noqa: F401
    from vlapro_envs.experts import make_expert

    task = "block-place-behind"
    env = gym.make(f"VLAPro/{task}-v0")
    obs, info = env.reset(seed=3)
    ex, expert = ZeroShotExtractor(minilm), make_expert(task)
    ex.reset(get_task(task).instructions[0])
    right = n = 0
    actions = set()
    for _ in range(200):
        z = ex(obs, WRONG_INFO, [])
        right += z.key() == tuple(info["procedural_state"][f] for f in ("action", "entity_shape", "ee_orientation", "target_point"))
        n += 1
        actions.add(z.action)
        obs, _, term, trunc, info = env.step(expert(obs))
        if term or trunc or info["success"]:
            break
    env.close()
    assert actions == {"pick", "place"}
    assert right / n >= 0.9


def test_bad_config_and_calls_raise_typed_errors():
    from vlapro_envs.experiments.embedders import HashEmbedder as ExactMatchEmbedder  # no model: only the errors matter

    with pytest.raises(ConfigError):
        ZeroShotConfig(perception="pixels")
    with pytest.raises(ConfigError):
        ZeroShotConfig(window=0)
    with pytest.raises(ConfigError):
        ZeroShotConfig(lift_dz=0.2, over_dz=0.1)
    with pytest.raises(ConfigError):
        ZeroShotConfig.from_dict({"perceptoin": "state"})
    with pytest.raises(ConfigError):
        ZeroShotExtractor(ExactMatchEmbedder(), keywords="yes")
    ex = ZeroShotExtractor(ExactMatchEmbedder(), {"perception": "proprio"})
    assert ex.config.perception == "proprio"
    with pytest.raises(ExtractorStateError):
        ex(np.zeros(39), {}, [])
    with pytest.raises(ExtractorArgumentError):
        ex.reset("")
    ex.reset("Push the puck to the goal.")
    with pytest.raises(ExtractorArgumentError):
        ex(np.zeros(2), {}, [])
    with pytest.raises(ExtractorArgumentError):
        ZeroShotExtractor(ExactMatchEmbedder(), config=3)
