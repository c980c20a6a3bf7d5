"""Writes vlapro_envs/data/tasks.json from the table below (kept for review; the JSON is the data).

Stage tuple: (subtask, action, entity_shape, ee_orientation, target_point, completion predicates).

Approach stages (catalog version 2): the tables below still write each task's approach as a
``reach`` stage, as the experts execute it, but VLA-Pro's schema (appendix A.2) has no
separate approach stage: the approach is part of the stage whose action it serves. Before the
JSON is written, :func:`merge_approach` folds every ``reach`` stage that precedes a non-reach
stage into that stage (its subtask says "reach ... and ..."; its completion test is the served
stage's). A ``reach`` stage survives only where reaching is the procedure itself (``reach``,
``reach-wall``: nothing follows it but more reaching).
"""
import json, pathlib

from vlapro_envs.storage import atomic_write_text  # the one atomic writer

V, H = "vertical", "horizontal"
SUCC = [["success"]]
def near(a, b, r, axes="xyz"): return ["near", a, b, r, axes]
def st(sub, a, o, e, p, done): return dict(subtask=sub, action=a, entity_shape=o, ee_orientation=e, target_point=p, done=done)
def reach(obj, o, e, p, r=0.04, axes="xyz"): return st(f"reach the {obj}", "reach", o, e, p, [near("hand", "obj", r, axes)])
def pick(obj, o, p, dz=0.01): return st(f"pick up the {obj}", "pick", o, V, p, [["grasped"], ["lifted", dz]])

T = {}
RATIONALE = {
 "block-place-behind": "Dominant-bias test (like VLA-Pro's place_bell_behind): seven seen tasks place onto/into their goal; only pick-place-behind places behind the marker.",
 "block-place-left": "Dominant-bias test: the seen set places onto the marker; only pick-place-left places to its left, and the block is a new entity.",
 "block-place-right": "Dominant-bias test: the seen set places onto the marker; only pick-place-right places to its right, and the block is a new entity.",
 "block-push-behind": "Dominant-bias test: seen pushes end on the goal (push, block-push); only push-behind pushes a tabletop object past the marker.",
 "button-press-wall": "Same horizontal button press as button-press, but a wall forces a first reach-over stage no seen task has.",
 "handle-press-side": "handle-press's vertical press, on a handle turned sideways: the press point moves from the front to the end.",
 "door-lock": "A vertical press like handle-press, on a lever instead of a handle: tests transfer across entity shape.",
 "push-wall": "push's reach-and-push with an extra push-around stage: the dominant push must be bent around an obstacle.",
 "plate-slide-back-side": "A goal-directed tabletop push, which push's procedure does (88 %); plate-slide-side pushes the mirrored way (0 %).",
 "sweep": "sweep-into's horizontal sweep of the block, but toward the table edge instead of into the hole.",
 "soccer": "push's procedure on a ball (spherical, not a puck) into a net (inside, not onto a marker).",
 "door-close": "A horizontal push that swings a hinged panel shut, as window-open pushes its sash sideways (72 %); faucet-open's expert also closes the door (100 %) but turns, a different action (catalog 1's source).",
 "window-close": "window-open in reverse: the same horizontal slide of the same handle, toward the other side.",
 "faucet-close": "faucet-open's turn of the same handle, the other way round (its expert: 0 %); drawer-close's horizontal push closes it (72 %) but is another action (catalog 1's source).",
 "handle-pull-side": "Hard case, kept on purpose: handle-pull's upward pull on a handle turned sideways; no seen expert reaches under its end (0 % from every pull source).",
 "peg-unplug-side": "Hard case, kept on purpose: drawer-open's horizontal pull is the procedure, but no seen expert grasps a sideways peg (every pull source <= 10 %).",
 "pick-place-wall": "pick-place with a lift-over-the-wall stage in between: the dominant pick-and-place must be raised.",
 "pick-out-of-hole": "pick-place's pick and place, but the puck is grasped inside a hole (different target point).",
 "disassemble": "Grasp an elongated part by its end and pull it free upward: peg-insert-side's end grasp carries over (98 %); assembly's expert places downward and fails (2 %).",
 "hand-insert": "Lift a grasped object and lower it onto a target below its start, as box-close lowers the lid (100 %); peg-insert-side's horizontal insertion reaches 8 %.",
 "reach-wall": "reach with a wall in the way: a reach-over stage precedes the plain reach."
}


def task(name, family, split, instruction, stages, source=None, env=None, variant_of=None, biased=False):
    T[name] = dict(name=name, env=env or f"{name}-v3", family=family, split=split, source_task=source,
                   variant_of=variant_of, biased=biased, rationale=RATIONALE.get(name),
                   instruction=instruction, stages=stages)

# --- press ------------------------------------------------------------------------------
task("button-press-topdown", "press", "seen", "Press the button down from above.",
     [reach("button", "button", V, "top", 0.03, "xy"), st("press the button down", "press", "button", V, "top", SUCC)])
task("button-press", "press", "seen", "Push the button on the front of the box.",
     [reach("button", "button", H, "front", 0.04, "xz"), st("press the button in", "press", "button", H, "front", SUCC)])
task("handle-press", "press", "seen", "Press the handle down.",
     [reach("handle", "handle", V, "front", 0.04, "xy"), st("press the handle down", "press", "handle", V, "front", SUCC)])
task("coffee-button", "press", "pretrain", "Press the button on the coffee machine.",
     [reach("coffee machine button", "button", H, "front", 0.04, "xz"), st("press the coffee button", "press", "button", H, "front", SUCC)])
task("button-press-topdown-wall", "press", "pretrain", "Press the button from above, reaching past the wall.",
     [reach("button", "button", V, "top", 0.03, "xy"), st("press the button down", "press", "button", V, "top", SUCC)])
task("button-press-wall", "press", "unseen", "Reach over the wall and push the button.",
     [st("reach over the wall", "reach", "other", V, "top", [near("hand", "obj", 0.1, "y")]),
      reach("button", "button", H, "front", 0.04, "xz"), st("press the button in", "press", "button", H, "front", SUCC)],
     source="button-press")
task("handle-press-side", "press", "unseen", "Press down the end of the sideways handle.",
     [reach("handle end", "handle", V, "end", 0.04, "xy"), st("press the handle end down", "press", "handle", V, "end", SUCC)],
     source="handle-press")
task("door-lock", "press", "unseen", "Lock the door by pressing the lock lever down.",
     [reach("lock lever", "lever", V, "top", 0.04, "xy"), st("press the lock lever down", "press", "lever", V, "top", SUCC)],
     source="handle-press")

# --- push / slide -------------------------------------------------------------------------
task("push", "push", "seen", "Push the puck to the goal.",
     [reach("puck", "upright_cylindrical", V, "center", 0.03), st("push the puck to the goal", "push", "upright_cylindrical", V, "center", SUCC)])
task("plate-slide", "push", "seen", "Slide the plate forward into the goal.",
     [reach("plate", "plate", V, "front", 0.05), st("slide the plate into the goal", "push", "plate", H, "back", SUCC)])
task("plate-slide-side", "push", "seen", "Slide the plate sideways into the goal.",
     [reach("plate", "plate", V, "right", 0.05), st("slide the plate sideways into the goal", "push", "plate", H, "left", SUCC)])
task("sweep-into", "push", "seen", "Sweep the block into the hole.",
     [reach("block", "cuboid", V, "center", 0.03), st("sweep the block into the hole", "push", "cuboid", H, "inside", SUCC)])
task("coffee-push", "push", "seen", "Push the mug under the coffee machine.",
     [reach("mug", "upright_cylindrical", V, "center", 0.04), st("push the mug under the machine", "push", "upright_cylindrical", H, "back", SUCC)])
task("push-wall", "push", "unseen", "Push the puck around the wall to the goal.",
     [reach("puck", "upright_cylindrical", V, "center", 0.05),
      st("push the puck around the wall", "push", "upright_cylindrical", V, "left", [["moved", "obj", 0.05]]),
      st("push the puck to the goal", "push", "upright_cylindrical", V, "center", SUCC)], source="push")
task("plate-slide-back-side", "push", "unseen", "Slide the plate sideways out of the goal toward the other side.",
     [reach("plate", "plate", V, "left", 0.05), st("slide the plate to the right", "push", "plate", H, "right", SUCC)],
     source="push")
task("sweep", "push", "unseen", "Sweep the block off the edge of the table.",
     [reach("block", "cuboid", V, "center", 0.03), st("sweep the block off the table edge", "push", "cuboid", H, "end", SUCC)],
     source="sweep-into")
task("soccer", "push", "unseen", "Kick the ball into the net.",
     [reach("ball", "spherical", V, "center", 0.05), st("push the ball into the net", "push", "spherical", H, "inside", SUCC)],
     source="push")
task("plate-slide-back", "push", "pretrain", "Drag the plate back out of the goal.",
     [reach("plate", "plate", V, "back", 0.05), st("drag the plate toward you", "drag", "plate", H, "front", SUCC)])
task("push-back", "push", "pretrain", "Pull the puck back to the goal.",
     [reach("puck", "upright_cylindrical", V, "center", 0.03), st("drag the puck back", "drag", "upright_cylindrical", V, "front", SUCC)])

# --- articulated open / close ---------------------------------------------------------------
task("drawer-open", "articulated", "seen", "Open the drawer.",
     [reach("drawer handle", "drawer", V, "front", 0.04), st("pull the drawer open", "pull", "drawer", H, "front", SUCC)])
task("drawer-close", "articulated", "seen", "Close the drawer.",
     [reach("drawer front", "drawer", V, "front", 0.05), st("push the drawer closed", "push", "drawer", H, "back", SUCC)])
task("door-open", "articulated", "seen", "Open the door.",
     [reach("door handle", "door", H, "end", 0.05), st("pull the door open", "pull", "door", H, "end", SUCC)])
task("window-open", "articulated", "seen", "Slide the window open.",
     [reach("window handle", "window", H, "left", 0.05), st("slide the window open", "push", "window", H, "right", SUCC)])
task("faucet-open", "articulated", "seen", "Turn the faucet on.",
     [reach("faucet handle", "faucet", H, "end", 0.05), st("turn the faucet handle", "turn", "faucet", H, "right", SUCC)])
task("door-unlock", "articulated", "seen", "Unlock the door by turning the lock.",
     [reach("lock lever", "lever", V, "top", 0.05), st("turn the lock lever", "turn", "lever", H, "right", SUCC)])
task("dial-turn", "articulated", "seen", "Turn the dial.",
     [reach("dial", "dial", V, "rim", 0.05), st("turn the dial", "turn", "dial", H, "rim", SUCC)])
task("door-close", "articulated", "unseen", "Close the door.",
     [reach("door", "door", H, "end", 0.08), st("push the door closed", "push", "door", H, "end", SUCC)], source="window-open")
task("window-close", "articulated", "unseen", "Slide the window closed.",
     [reach("window handle", "window", H, "right", 0.05), st("slide the window closed", "push", "window", H, "left", SUCC)],
     source="window-open")
task("faucet-close", "articulated", "unseen", "Turn the faucet off.",
     [reach("faucet handle", "faucet", H, "end", 0.05), st("turn the faucet handle back", "turn", "faucet", H, "left", SUCC)],
     source="faucet-open")

# --- pull -------------------------------------------------------------------------------------
task("lever-pull", "pull", "seen", "Pull the lever up.",
     [reach("lever end", "lever", H, "end", 0.06), st("pull the lever up", "pull", "lever", V, "end", SUCC)])
task("handle-pull", "pull", "seen", "Pull the handle up.",
     [reach("handle", "handle", H, "front", 0.05), st("pull the handle up", "pull", "handle", V, "front", SUCC)])
task("coffee-pull", "pull", "seen", "Pull the mug out from under the coffee machine.",
     [pick("mug", "upright_cylindrical", "center", 0.0), st("drag the mug toward you", "drag", "upright_cylindrical", V, "front", SUCC)])
task("handle-pull-side", "pull", "unseen", "Pull up the end of the sideways handle.",
     [reach("handle end", "handle", H, "end", 0.05), st("pull the handle end up", "pull", "handle", V, "end", SUCC)],
     source="handle-pull")
task("peg-unplug-side", "pull", "unseen", "Unplug the peg sideways.",
     [pick("peg", "peg", "end", 0.0), st("pull the peg out sideways", "pull", "peg", H, "right", SUCC)], source="drawer-open")
task("stick-pull", "pull", "pretrain", "Use the stick to pull the thermos to the goal.",
     [pick("stick", "stick", "end"), st("hook the thermos handle with the stick", "insert", "stick", H, "inside", [near("obj", "obj2", 0.08)]),
      st("drag the thermos to the goal", "drag", "upright_cylindrical", H, "front", SUCC)])

# --- pick and place ---------------------------------------------------------------------------
task("pick-place", "pick_place", "seen", "Pick up the puck and place it at the goal.",
     [pick("puck", "upright_cylindrical", "center"), st("place the puck at the goal", "place", "upright_cylindrical", V, "center", SUCC)])
task("bin-picking", "pick_place", "seen", "Pick up the cube and drop it into the other bin.",
     [pick("cube", "cuboid", "center"), st("place the cube into the bin", "place", "cuboid", V, "inside", SUCC)])
task("shelf-place", "pick_place", "seen", "Pick up the block and put it on the shelf.",
     [pick("block", "cuboid", "center"), st("place the block on the shelf", "place", "cuboid", V, "top", SUCC)])
task("basketball", "pick_place", "seen", "Pick up the ball and dunk it through the hoop.",
     [pick("ball", "spherical", "center"), st("drop the ball into the hoop", "place", "spherical", V, "inside", SUCC)])
task("box-close", "pick_place", "seen", "Pick up the lid and close the box with it.",
     [pick("lid", "handle", "top"), st("place the lid on the box", "place", "handle", V, "top", SUCC)])
task("assembly", "pick_place", "seen", "Pick up the ring and put it onto the peg.",
     [pick("ring", "ring", "end"), st("place the ring over the peg", "place", "ring", V, "top", SUCC)])
task("peg-insert-side", "pick_place", "seen", "Pick up the peg and insert it sideways into the hole.",
     [pick("peg", "peg", "end"), st("insert the peg into the hole", "insert", "peg", H, "inside", SUCC)])
task("pick-place-wall", "pick_place", "unseen", "Pick up the puck and place it at the goal behind the wall.",
     [pick("puck", "upright_cylindrical", "center"),
      st("lift the puck over the wall", "place", "upright_cylindrical", V, "top", [["lifted", 0.1]]),
      st("place the puck at the goal", "place", "upright_cylindrical", V, "center", SUCC)], source="pick-place")
task("pick-out-of-hole", "pick_place", "unseen", "Pick the puck out of the hole and place it at the goal.",
     [pick("puck", "upright_cylindrical", "inside"), st("place the puck at the goal", "place", "upright_cylindrical", V, "center", SUCC)],
     source="pick-place")
task("disassemble", "pick_place", "unseen", "Pick up the ring and lift it off the peg.",
     [pick("ring", "ring", "end"), st("pull the ring off the peg", "pull", "ring", V, "top", SUCC)], source="peg-insert-side")
task("hand-insert", "pick_place", "unseen", "Pick up the puck and insert it into the hole.",
     [pick("puck", "upright_cylindrical", "center", 0.0), st("insert the puck into the hole", "insert", "upright_cylindrical", V, "inside", SUCC)],
     source="box-close")

# --- reach ------------------------------------------------------------------------------------
task("reach", "reach", "seen", "Reach the goal position.",
     [st("reach the goal", "reach", "other", V, "center", SUCC)])
task("reach-wall", "reach", "unseen", "Reach over the wall to the goal position.",
     [st("reach over the wall", "reach", "other", V, "top", [near("hand", "goal", 0.2, "y")]),
      st("reach the goal", "reach", "other", V, "center", SUCC)], source="reach")

# --- tools (pretraining only) -------------------------------------------------------------------
task("hammer", "tool", "pretrain", "Pick up the hammer and hammer the nail in.",
     [pick("hammer", "handle", "end"), st("hit the nail with the hammer", "push", "other", H, "end", SUCC)])
task("stick-push", "tool", "pretrain", "Use the stick to push the thermos to the goal.",
     [pick("stick", "stick", "end"), st("push the thermos with the stick", "push", "upright_cylindrical", H, "back", SUCC)])

# --- procedural variants (vlapro_envs/variants.py): one field changed ---------------------------
CYL, BOX = "upright_cylindrical", "cuboid"
def place_rel(obj, o, where, p):
    return st(f"place the {obj} {where} the marker", "place", o, V, p, SUCC)
def push_rel(obj, o, where, p):
    return st(f"push the {obj} {where} the marker", "push", o, V, p, SUCC)
task("pick-place-behind", "relational", "seen", "Pick up the puck and place it behind the blue marker.",
     [pick("puck", CYL, "center"), place_rel("puck", CYL, "behind", "back")], variant_of="pick-place")
task("pick-place-left", "relational", "seen", "Pick up the puck and place it to the left of the blue marker.",
     [pick("puck", CYL, "center"), place_rel("puck", CYL, "left of", "left")], variant_of="pick-place")
task("pick-place-right", "relational", "seen", "Pick up the puck and place it to the right of the blue marker.",
     [pick("puck", CYL, "center"), place_rel("puck", CYL, "right of", "right")], variant_of="pick-place")
task("push-behind", "relational", "seen", "Push the puck past the blue marker so it stops behind it.",
     [reach("puck", CYL, V, "center", 0.03), push_rel("puck", CYL, "behind", "back")], variant_of="push")
task("block-place", "relational", "seen", "Pick up the block and place it on the blue marker.",
     [pick("block", BOX, "center"), st("place the block on the marker", "place", BOX, V, "center", SUCC)], variant_of="pick-place")
task("block-push", "relational", "seen", "Push the block onto the blue marker.",
     [reach("block", BOX, V, "center", 0.03), st("push the block onto the marker", "push", BOX, V, "center", SUCC)], variant_of="push")
task("block-place-behind", "relational", "unseen", "Pick up the block and set it down behind the blue marker.",
     [pick("block", BOX, "center"), place_rel("block", BOX, "behind", "back")], source="pick-place-behind",
     variant_of="block-place", biased=True)
task("block-place-left", "relational", "unseen", "Pick up the block and set it down left of the blue marker.",
     [pick("block", BOX, "center"), place_rel("block", BOX, "left of", "left")], source="pick-place-left",
     variant_of="block-place", biased=True)
task("block-place-right", "relational", "unseen", "Pick up the block and set it down right of the blue marker.",
     [pick("block", BOX, "center"), place_rel("block", BOX, "right of", "right")], source="pick-place-right",
     variant_of="block-place", biased=True)
task("block-push-behind", "relational", "unseen", "Slide the block past the blue marker so it stops behind it.",
     [reach("block", BOX, V, "center", 0.03), push_rel("block", BOX, "behind", "back")], source="push-behind",
     variant_of="block-push", biased=True)

CATALOG_VERSION = 2
"""1: approach (``reach``) stages of their own; 2: approach folded into the stage it serves."""


def merge_approach(stages):
    """Fold each ``reach`` stage that precedes a non-reach stage into the next non-reach stage."""
    out, pending = [], []
    for i, stage in enumerate(stages):
        later = stages[i + 1:]
        if stage["action"] == "reach" and any(z["action"] != "reach" for z in later):
            pending.append(stage)
            continue
        if pending:
            lead = " and ".join(z["subtask"] for z in pending)
            stage = dict(stage, subtask=f"{lead}, then {stage['subtask']}")
            pending = []
        out.append(stage)
    return out


for t in T.values():
    t["stages"] = merge_approach(t["stages"])

out = pathlib.Path(__file__).resolve().parents[1] / "vlapro_envs" / "data" / "tasks.json"
tasks = [T[name] for name in sorted(T)]
atomic_write_text(out, json.dumps({"catalog_version": CATALOG_VERSION, "tasks": tasks}, indent=1) + "\n")

# --- tracks (vlapro_envs/tracks.py checks the table-4 rule on load) ------------------------------
PAPER_SEEN = ("pick-place", "block-place", "shelf-place", "pick-place-behind", "pick-place-left", "pick-place-right",
              "push", "push-behind", "sweep-into", "window-open", "drawer-close", "coffee-push")
PAPER_UNSEEN = [
    ("block-place-behind", "pick-place-behind", -1,
     "place_bell_behind's test: two seen tasks place on the marker; only pick-place-behind places behind it."),
    ("block-place-left", "pick-place-left", -1, "The place-on-marker habit against the one seen place-left memory."),
    ("block-place-right", "pick-place-right", -1, "The place-on-marker habit against the one seen place-right memory."),
    ("block-push-behind", "push-behind", -1, "The seen push habit is horizontal toward the back (drawer-close, coffee-push); push-behind is the one vertical push past a marker."),
    ("pick-place-wall", "shelf-place", 1,
     "Its procedure departs from pick-place at the lift over the wall (a place at the top, as onto the shelf); "
     "the last stage is pick-place's own."),
    ("sweep", "sweep-into", -1, "sweep-into's horizontal sweep of the same block, off the edge instead of into the hole."),
    ("soccer", "sweep-into", -1, "A horizontal push of an object into an opening (the net), as sweep-into pushes the block into the hole."),
    ("window-close", "window-open", -1, "The same horizontal slide of the same window handle, toward the other side."),
    ("plate-slide-back-side", "window-open", -1,
     "A horizontal sideways push toward the right, window-open's procedure, on a plate instead of a window."),
    ("push-wall", "push", -1, "push's vertical push of the puck onto the goal, after a detour around the wall."),
]
TRACKS = [{
    "name": "paper", "family": "paper",
    "description": "VLA-Pro's protocol (sec. 4.1, 5.2, table 4): a curated memory set biased toward the "
                   "opposite procedure, each unseen task with a unique most similar source sharing the field "
                   "its stage's action emphasises.",
    "seen": list(PAPER_SEEN), "memories": list(PAPER_SEEN),
    "unseen": [dict(task=t, source=s, stage=m, rationale=r) for t, s, m, r in PAPER_UNSEEN],
}]
TASK_SETS = json.loads((out.parent / "tracks.json").read_text()).get("task_sets", {})  # named task sets: kept as written
atomic_write_text(out.parent / "tracks.json",
                  json.dumps({"tracks_version": 1, "tracks": TRACKS, "task_sets": TASK_SETS}, indent=1) + "\n")
print(len(tasks), "tasks;", {s: sum(t["split"] == s for t in tasks) for s in ("seen", "unseen", "pretrain")})
