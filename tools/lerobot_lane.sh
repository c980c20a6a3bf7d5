#!/usr/bin/env bash
# The opt-in LeRobot lane (not part of CI): LeRobot's own tools on VLAPro envs.
#
# Size and time (measured 2026-12 on a shared 2-core CPU machine, see docs/ecosystem.md "LeRobot"):
#   the venv is 6.1 GB (torch 2.11 from PyPI is its CUDA build: most of it is nvidia-* wheels);
#   install 76 s with an empty pip cache here (PyPI reached at this machine's speed; 97 s with a warm cache in an
#   earlier session); on a quiet machine (a busy one: x2-10) eval on a task 17 s and on a 3-task family 25 s,
#   demos + LeRobotDataset export 5 s, 20 ACT training steps 18 s, engine stage 15 s; the prior stage about 90 s
#   (BehaviorVLA 6 s, export with the prior 14 s, 20 ACT steps 57 s, engine 16 s, on cores shared with training).
#
# Why a venv of its own: LeRobot 0.6.1 needs Python >= 3.12 and torch < 2.12; its [metaworld]
# extra pins metaworld 3.0.0 (we need 3.1.1). Our package's base install has no torch at all (torch
# is only in our [memory] extra, whose range >=2.4,<=2.13 overlaps LeRobot's), so ONE resolver
# call installs LeRobot with our base package and the [demos] and [policies] extras (Minari; torch, peft, mambapy,
# SB3 in ranges that admit LeRobot's): pip picks the torch LeRobot wants and nothing of ours conflicts. We never
# install lerobot[metaworld].
#
# After training, the `engine` stage runs that trained ACT through OUR rollout engine (Method("lerobot") via
# run_jobs, batched, policy.reset() per job) on two VLAPro tasks, then trains one peft LoRA per seen task
# on the policy's own loss (lerobot_bridge.bank) and runs it again under ProceduralMemoryWrapper.
#
# The `prior` stage trains a small BehaviorVLA on the dataset stage's demos, exports them with its phase prior in
# observation.state (--phase-prior), trains a fresh ACT on that export and runs it in the engine under PhasePriorWrapper.
#
# Usage: tools/lerobot_lane.sh [install] [eval] [dataset] [train] [engine] [prior]   (no argument: all six)
# Environment: VLAPRO_LEROBOT_VENV (default <repo>/artifacts/lerobot-venv),
#              VLAPRO_LEROBOT_OUT (default <repo>/artifacts/lerobot: datasets, checkpoints, records),
#              PYTHON312 (a Python 3.12 interpreter; default `python3.12` on PATH).
set -euo pipefail

REPO="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
VENV="${VLAPRO_LEROBOT_VENV:-$REPO/artifacts/lerobot-venv}"
OUT="${VLAPRO_LEROBOT_OUT:-$REPO/artifacts/lerobot}"
find_python312() {
    # the first interpreter that runs and is >= 3.12: python3.12 / python3.13 on PATH (a pyenv shim there
    # may point at no installed version, so each is run, not only found), then pyenv's installed 3.12 / 3.13
    local c
    for c in python3.12 python3.13 $(ls -d "${PYENV_ROOT:-$HOME/.pyenv}"/versions/3.1[23]*/bin/python3 2>/dev/null); do
        if "$c" -c 'import sys; assert sys.version_info >= (3, 12)' 2>/dev/null; then
            "$c" -c 'import sys; print(sys.executable)'
            return
        fi
    done
}
PYTHON312="${PYTHON312:-$(find_python312)}"
[ -n "$PYTHON312" ] || { echo "lerobot-lane: no Python >= 3.12 found; set PYTHON312=/path/to/python3.12" >&2; exit 2; }
STAGES=("$@")
[ ${#STAGES[@]} -eq 0 ] && STAGES=(install eval dataset train engine prior)
export MUJOCO_GL="${MUJOCO_GL:-egl}" HF_HUB_OFFLINE=1 WANDB_MODE=disabled TOKENIZERS_PARALLELISM=false

stamp() { echo "[lerobot-lane $(date +%H:%M:%S)] $*"; }
timed() { local t0=$SECONDS; "$@"; stamp "done in $((SECONDS - t0)) s: $*"; }

do_install() {
    if [ -x "$VENV/bin/lerobot-eval" ] && "$VENV/bin/python" -c "import lerobot, peft, mambapy, vlapro_envs" 2>/dev/null; then
        stamp "venv $VENV already has lerobot and vlapro_envs: kept"
        return
    fi
    "$PYTHON312" -c 'import sys; assert sys.version_info >= (3, 12), sys.version' \
        || { echo "lerobot_lane: PYTHON312=$PYTHON312 is not Python >= 3.12 (LeRobot 0.6.1 needs it)" >&2; exit 2; }
    mkdir -p "$(dirname "$VENV")"
    timed "$PYTHON312" -m venv "$VENV"
    timed "$VENV/bin/pip" install -q --upgrade pip
    # one resolver call: LeRobot (with its dataset and training extras) and our package, editable, with
    # [policies] (peft for the LoRA of the engine stage, mambapy for the prior stage's BehaviorVLA; its torch range overlaps LeRobot's)
    timed "$VENV/bin/pip" install "lerobot[dataset,training]==0.6.1" -e "$REPO[demos,policies]"
    stamp "venv size: $(du -sh "$VENV" | cut -f1)"
    "$VENV/bin/python" -c "import lerobot, torch, vlapro_envs; print('lerobot', lerobot.__version__, 'torch', torch.__version__)"
}

BRIDGE=vlapro_envs.experiments.lerobot_bridge
FRESH_ACT=(--policy.type=act --policy.pretrained_backbone_weights=null --policy.device=cpu --policy.push_to_hub=false
           --policy.chunk_size=20 --policy.n_action_steps=20)
SMALL_ENV=(--env.observation_height=64 --env.observation_width=64 --env.episode_length=60)

do_eval() {
    # LeRobot's own lerobot-eval, unchanged, on a task and on a family split (fresh ACT: random weights)
    for spec in reach press/unseen; do
        local out="$OUT/eval_${spec//\//_}"
        rm -rf "$out"
        timed "$VENV/bin/lerobot-eval" --env.discover_packages_path=$BRIDGE --env.type=vlapro --env.task="$spec" \
            "${SMALL_ENV[@]}" "${FRESH_ACT[@]}" --eval.n_episodes=2 --eval.batch_size=2 --output_dir="$out"
        "$VENV/bin/python" -c "import json,sys; d=json.load(open(sys.argv[1])); print('per_task', [(t['task_group'], t['task_id'], t['metrics']['successes']) for t in d['per_task']]); print('per_group', {g: v['pc_success'] for g, v in d['per_group'].items()}); print('overall', d['overall']['pc_success'], d['overall']['n_episodes'])" "$out/eval_info.json"
    done
}

do_dataset() {
    # our scripted-expert demos (Minari), then the same demos as a LeRobotDataset through LeRobot's API:
    # frames + agent_pos (--state agent_pos, the default with --pixels), as LeRobot's Meta-World setup
    rm -rf "$OUT/lerobot_dataset"
    timed "$VENV/bin/vlapro" demos --format lerobot --tasks reach,button-press --episodes 3 --pixels --frame-size 64 \
        --state agent_pos --root "$OUT/minari" --out "$OUT/lerobot_dataset" --repo-id vlapro/lane
    "$VENV/bin/python" -c "from lerobot.datasets.lerobot_dataset import LeRobotDataset as D; d=D('vlapro/lane', root='$OUT/lerobot_dataset'); f=d[0]; print('loaded', d.num_episodes, 'episodes', d.num_frames, 'frames; frame 0 keys', sorted(f)); print('stage', f['stage'], 'procedural_state.action', f['procedural_state.action'], 'task', f['task'])"
}

do_train() {
    rm -rf "$OUT/train"
    timed "$VENV/bin/lerobot-train" --dataset.repo_id=vlapro/lane --dataset.root="$OUT/lerobot_dataset" \
        "${FRESH_ACT[@]}" --steps=20 --batch_size=4 --log_freq=5 --save_freq=20 --num_workers=0 \
        --wandb.enable=false --output_dir="$OUT/train"
    ls "$OUT/train/checkpoints/last/pretrained_model"
    "$VENV/bin/python" -c "import json,sys; print('input_features', sorted(json.load(open(sys.argv[1]))['input_features']))" \
        "$OUT/train/checkpoints/last/pretrained_model/config.json"
}

do_engine() {
    # the ACT trained above, through our engine: base, then a LoRA bank (peft) under ProceduralMemoryWrapper
    local run="$OUT/train/checkpoints/last/pretrained_model"
    rm -rf "$run/bank" "$OUT/engine_records.json"
    timed "$VENV/bin/python" - "$run" "$OUT" <<'PY'
import sys, time
from vlapro_envs.storage import atomic_write_text, dumps_json
from vlapro_envs.experiments.engine import Job, LocalBackend, Method, run_jobs
from vlapro_envs.experiments.lerobot_bridge.bank import train_policy_bank

run, out = sys.argv[1], sys.argv[2]
seeds, steps = (0, 1, 2), 60
def go(label, method, tasks):
    jobs = [Job(method, t, seeds, run=run, max_steps=steps) for t in tasks]
    t0 = time.perf_counter()
    recs = run_jobs(jobs, LocalBackend(workers=1), progress=False)
    n = sum(r.steps for r in recs)
    print(f"{label}: {len(recs)} episodes, {n} env steps in {time.perf_counter() - t0:.1f} s")
    for r in recs:
        print(f"  {r.task:13s} seed {r.seed}  success {r.success!s:5s}  steps {r.steps:3d}  reward {r.reward:7.3f}"
              + (f"  retrievals {r.extra['retrievals'][:2]}..." if r.extra.get("retrievals") else ""))
    return [r.to_dict() for r in recs]
base = go("base ACT (auto obs_type)", Method("lerobot"), ["reach", "button-press"])
t0 = time.perf_counter()
s = train_policy_bank(run, f"{out}/lerobot_dataset", repo_id="vlapro/lane", steps=3, batch_size=4)
print(f"bank: tasks {s['tasks']}, states {s['states']}, LoRA on {s['layers']} linear layers, "
      f"losses {s['losses']}, in {time.perf_counter() - t0:.1f} s")
mem = go("ACT under ProceduralMemoryWrapper (k=2)", Method("lerobot", params=(("memory", True),)), ["reach", "push"])
same = [a["reward"] == b["reward"] for a, b in zip(base[:3], mem[:3])]
print("reach rewards identical with and without memory:", same)
atomic_write_text(f"{out}/engine_records.json", dumps_json({"base": base, "memory": mem, "bank": s}))
PY
}

do_prior() {
    # BehaviorVLA's phase prior as an ACT input (lerobot_bridge.prior): a small BehaviorVLA (VBE + PBD) trained on
    # the dataset stage's demos (their state), those demos exported with the prior appended to observation.state,
    # a fresh ACT trained on that export, then run by our engine with each env under PhasePriorWrapper
    rm -rf "$OUT/prior_model" "$OUT/lerobot_dataset_prior" "$OUT/train_prior" "$OUT/prior_records.json"
    timed "$VENV/bin/python" - "$OUT" <<'PY'
import sys, time, torch
from vlapro_envs.experiments.demos import load_demos
from vlapro_envs.memory.prototypes import PrototypeConfig
from vlapro_envs.policies.base import InstructionEncoder
from vlapro_envs.policies.behavior_config import BehaviorVLAConfig
from vlapro_envs.policies.behavior_data import BehaviorSequences
from vlapro_envs.policies.behavior_vla import BehaviorVLA, build_prototype_bank, save_behavior_vla
from vlapro_envs.policies.stage1 import Stage1Config, train_stage1
from vlapro_envs.policies.stage2 import train_stage2
from vlapro_envs.policies.vbe import VBEConfig

out = sys.argv[1]
torch.manual_seed(0)
t0 = time.perf_counter()
episodes = [ep for t in ("reach", "button-press") for ep in load_demos(t, root=f"{out}/minari")]
data, embed = BehaviorSequences(episodes, frame_skip=4), InstructionEncoder()
s1 = train_stage1(data, embed, Stage1Config(vbe=VBEConfig(d_model=16, n_layers=1, n_heads=2), steps=20, batch_size=4,
                                            progress=False))
bank = build_prototype_bank(s1, data, embed, PrototypeConfig(K=3, kappa=0.1))
model = BehaviorVLA(BehaviorVLAConfig(use_vbe=True, use_pbd=True, K=3, steps=20, batch_size=32, flow_hidden=32,
                                      pbd_hidden=32, progress=False),
                    obs_dim=data.obs_dim, action_dim=data.action_dim, instruction_dim=384, pooled=data.pooled,
                    stage1=s1, bank=bank)
train_stage2(model, data, embed)
save_behavior_vla(model, f"{out}/prior_model")
print(f"BehaviorVLA (VBE + PBD, D={model.d}) on {len(episodes)} demos in {time.perf_counter() - t0:.1f} s")
PY
    timed "$VENV/bin/vlapro" demos --format lerobot --tasks reach,button-press --episodes 3 --pixels --frame-size 64 \
        --state agent_pos --root "$OUT/minari" --out "$OUT/lerobot_dataset_prior" --repo-id vlapro/lane_prior \
        --phase-prior "$OUT/prior_model"
    timed "$VENV/bin/lerobot-train" --dataset.repo_id=vlapro/lane_prior --dataset.root="$OUT/lerobot_dataset_prior" \
        "${FRESH_ACT[@]}" --steps=20 --batch_size=4 --log_freq=10 --save_freq=20 --num_workers=0 \
        --wandb.enable=false --output_dir="$OUT/train_prior"
    timed "$VENV/bin/python" - "$OUT" <<'PY'
import json, sys, time
from vlapro_envs.storage import atomic_write_text, dumps_json
from vlapro_envs.experiments.engine import Job, LocalBackend, Method, run_jobs

out = sys.argv[1]
run = f"{out}/train_prior/checkpoints/last/pretrained_model"
print("input_features", {k: v["shape"] for k, v in json.load(open(f"{run}/config.json"))["input_features"].items()})
jobs = [Job(Method("lerobot", params=(("phase_prior", f"{out}/prior_model"),)), t, (0, 1, 2), run=run, max_steps=60)
        for t in ("reach", "button-press")]
t0 = time.perf_counter()
recs = run_jobs(jobs, LocalBackend(workers=1), progress=False)
print(f"ACT on the phase prior (PhasePriorWrapper in the engine): {len(recs)} episodes, "
      f"{sum(r.steps for r in recs)} env steps in {time.perf_counter() - t0:.1f} s")
for r in recs:
    print(f"  {r.task:13s} seed {r.seed}  success {r.success!s:5s}  steps {r.steps:3d}  reward {r.reward:7.3f}")
print("observes:", recs[0].extra["phase_prior"]["observes"])
atomic_write_text(f"{out}/prior_records.json", dumps_json({"records": [r.to_dict() for r in recs]}))
PY
}

mkdir -p "$OUT"
for stage in "${STAGES[@]}"; do
    case "$stage" in
        install) do_install ;;
        eval) do_eval ;;
        dataset) do_dataset ;;
        train) do_train ;;
        engine) do_engine ;;
        prior) do_prior ;;
        *) echo "lerobot_lane: unknown stage $stage (stages: install eval dataset train engine prior)" >&2; exit 2 ;;
    esac
done
stamp "lane finished: ${STAGES[*]}"
