"""BehaviorVLA stage 2 (eq. 17): training features, the loss and the training loop of the flow and the PBD.

:func:`train_stage2` trains ``L_flow + lambda_prior L_prior`` over every step of every demo.
Features are pre-extracted with the frozen VBE (appendix B.2, :func:`stage2_features`);
``z_hat_proto`` is retrieved leave-one-out (the demo's own row excluded), so training sees what
inference sees. :func:`stage2_loss` is eq. 17 on a batch of rows (eq. 19 and eq. 20).
:func:`pretrain_shared_frame_encoder` runs only the frame-encoder pretraining of a stage-2 run
(:mod:`vlapro_envs.policies.frame_encoder`), to share its encoder between rows.
"""

from __future__ import annotations

from typing import Any, Mapping, Sequence

import numpy as np
import torch

from vlapro_envs.errors import ConfigError

from .behavior_data import BehaviorSequences
from .behavior_frames import check_frame_data, frame_batch
from .behavior_vla import BehaviorVLA
from .errors import PolicyInputError
from .frame_encoder import PretrainedFrameEncoder, pretrain_frame_encoder
from .pbd import prior_nll
from .stage1 import first_frames, vision_inputs
from .vision import random_shift

__all__ = [
    "leave_task_out_prototypes",
    "stage2_features",
    "stage2_loss",
    "train_stage2",
    "pretrain_shared_frame_encoder",
]


@torch.no_grad()
def leave_task_out_prototypes(model: BehaviorVLA, obs0_pooled: torch.Tensor, instruction: torch.Tensor,
                              tasks: Sequence[str], frames0: torch.Tensor | None = None) -> torch.Tensor:
    """Eq. 6 for each episode with every bank row of its own task left out: (B, D) ``z_hat_proto``.

    What retrieval gives a task the bank does not hold, for the training rows of
    :attr:`BehaviorVLAConfig.proto_task_out` (ours, not the paper's). ``frames0`` as in :meth:`BehaviorVLA.retrieve`.
    """
    own = torch.tensor([[t == r for r in model.bank.tasks] for t in tasks], dtype=torch.bool)
    if bool(own.all(1).any()):
        raise ConfigError("BehaviorVLAConfig.proto_task_out", model.config.proto_task_out,
                                     "needs a bank with rows of more than one task: leaving out an episode's own "
                                     "task leaves it nothing to retrieve")
    return model.retrieve(obs0_pooled, instruction, exclude=own, frames0=frames0)[0]


@torch.no_grad()
def stage2_features(model: BehaviorVLA, data: BehaviorSequences, embed: Any) -> dict[str, torch.Tensor]:
    """One training row per step ``t`` of every demo: state, instruction, chunk ``a[t:t+H]`` (+ mask), and
    with the VBE the frozen features: leave-one-out ``z_hat_proto`` of the episode and ``z_phase`` at
    ``t`` (the token at ``t`` of the frame-skipped sequence with offset ``t mod k``). With a
    frame-reading flow also ``step`` (the row's ``t``) and ``pixels``, the episodes' own uint8 frame
    arrays (T+1, H, W, 3) (not copied; :func:`stage2_loss` gathers each batch's frames from them); with a frame
    context that reads frames (:attr:`BehaviorVLAConfig.context_obs`) also ``obs0_state``, each episode's raw
    first state."""
    H = model.config.horizon
    if model.flow_reads_pixels:
        check_frame_data(model, data)
    obs, instr_ids, eps, steps, chunks, cmask, z_phase = [], [], [], [], [], [], []
    texts = sorted(set(data.instructions))
    tid = {t: i for i, t in enumerate(texts)}
    instr_table = embed(texts).float()
    obs0 = torch.from_numpy(data.pooled.norm_obs(np.stack([o[0] for o in data.obs])))
    z_proto = None
    z_other = None
    if model.config.use_vbe:
        instr0 = instr_table[[tid[t] for t in data.instructions]]
        frames0 = first_frames(data) if model.retrieval_reads_frames else None  # a pixel VBE's query reads O_0's frame
        z_proto, _, _ = model.retrieve(obs0, instr0, exclude=torch.arange(len(data)), frames0=frames0)
        if model.config.proto_task_out:
            z_other = leave_task_out_prototypes(model, obs0, instr0, data.task_names, frames0)
    vbe = model.stage1.model.vbe if model.config.use_vbe else None
    for i in range(len(data)):
        act = data.actions[i]
        T = len(act)
        pad = np.concatenate([act, np.repeat(act[-1:], H, 0)])
        t = np.arange(T)
        chunks.append(np.stack([pad[s:s + H] for s in t]))
        cmask.append((t[:, None] + np.arange(H)[None]) < T)
        obs.append(data.obs[i][:T])
        instr_ids.append(np.full(T, tid[data.instructions[i]]))
        eps.append(np.full(T, i))
        steps.append(t)
        if vbe is not None:
            zp = np.zeros((T, model.d), np.float32)
            st = model.stage1.stats_for(data.task_names[i])  # the demo's task, as the VBE was trained
            for o in range(min(data.frame_skip, T)):
                seq = data.sequence(i, o, stats=st)
                vis = torch.from_numpy(vision_inputs(model.stage1.model.config.vbe, seq))[None]
                out = vbe(vis, torch.from_numpy(seq["prev_actions"])[None])
                zp[seq["frames"]] = out.tokens[0].numpy()
            z_phase.append(zp)
    feats = {
        "obs": torch.from_numpy(np.concatenate(obs).astype(np.float32)),
        "instruction_ids": torch.from_numpy(np.concatenate(instr_ids)),
        "episode": torch.from_numpy(np.concatenate(eps)),
        "chunks": torch.from_numpy(np.concatenate(chunks).astype(np.float32)),
        "chunk_mask": torch.from_numpy(np.concatenate(cmask)),
        "instructions": instr_table,
        "obs0": obs0,
    }
    if vbe is not None:
        feats["z_phase"] = torch.from_numpy(np.concatenate(z_phase))
        feats["z_proto"] = z_proto
    if z_other is not None:
        feats["z_proto_task_out"] = z_other
    if model.flow_reads_pixels:
        feats["step"] = torch.from_numpy(np.concatenate(steps))
        feats["pixels"] = [torch.from_numpy(np.ascontiguousarray(px)) for px in data.pixels]
    if model.context_reads_frames:  # the frame context reads O_0 as the flow reads O_t: raw state and frame
        feats["obs0_state"] = torch.from_numpy(np.stack([o[0] for o in data.obs]).astype(np.float32))
    return feats


def stage2_loss(model: BehaviorVLA, feats: Mapping[str, torch.Tensor], idx: torch.Tensor,
                gen: torch.Generator | None = None) -> dict[str, torch.Tensor]:
    """BehaviorVLA eq. 17: ``L_flow (eq. 19) + lambda_prior * L_prior (eq. 20)`` on rows ``idx``.

    With ``config.detach_prior`` the flow reads ``mu_prior`` detached, so ``L_flow`` trains the flow
    (and its ``Proj``) but not the PBD, which then learns from ``L_prior`` alone. A frame-reading
    flow (``flow_obs``) reads each row's frame at ``O_t``, and a frame context that reads frames
    (``context_obs="frame"``) reads the flow's features of ``O_0`` and ``O_t``. In training, with
    ``config.proto_task_out`` = q > 0, each row reads its episode's leave-task-out prototype with probability q.
    """
    obs = feats["obs"][idx]
    ep = feats["episode"][idx]
    instr = feats["instructions"][feats["instruction_ids"][idx]]
    chunk, mask = feats["chunks"][idx], feats["chunk_mask"][idx]
    shift = model.config.flow_image_shift if model.training else 0
    pixels = None
    if model.flow_reads_pixels:
        pixels = frame_batch(feats, idx)  # (B, 3, H, W), uint8
        if shift:  # no draw at 0: earlier builds keep their stream
            pixels = random_shift(pixels, shift, gen)
    z_proto = z_phase = image_t = None
    if model.config.use_vbe:
        z_proto, z_phase = feats["z_proto"][ep], feats["z_phase"][idx]
        q = model.config.proto_task_out
        if q and model.training:  # no draw at 0: earlier builds keep their stream
            other = torch.rand(len(idx), generator=gen) < q
            z_proto = torch.where(other[:, None], feats["z_proto_task_out"][ep], z_proto)
    elif model.context_reads_frames:
        first = frame_batch(feats, idx, first=True)
        if shift:
            first = random_shift(first, shift, gen)
        image_t = model.flow.image_features(pixels)  # encoded once: the context and Phi read the same frame
        z_proto, z_phase = model.context(model.flow.frame_features(feats["obs0_state"][ep], first), instr,
                                         model.flow.frame_features(obs, image_features=image_t))
        pixels = None
    elif model.context is not None and model.pbd is not None:
        obs_n = (obs - model.flow.obs_mean) / model.flow.obs_std
        z_proto, z_phase = model.context(feats["obs0"][ep], instr, obs_n)
    prior = model.prior(z_proto, z_phase)
    mu = None if prior is None else (prior.mean.detach() if model.config.detach_prior else prior.mean)
    flow = model.flow.loss(chunk, obs, instr, z_proto=z_proto if model.config.use_vbe else None,
                           prior_mean=mu, action_mask=mask, generator=gen, pixels=pixels, image_features=image_t)
    out = {"flow": flow}
    total = flow
    if prior is not None:
        nll = prior_nll(prior, chunk, mask)
        out["prior_nll"] = nll
        total = total + model.config.lambda_prior * nll
    out["loss"] = total
    return out


def _pretrain_logged(model: BehaviorVLA, feats: Mapping[str, Any], extra: tuple[Any, Any] | None) -> None:
    """:func:`pretrain_frame_encoder`, its loss kept every 25 steps (and the last) in ``model.readout_log``."""
    losses = pretrain_frame_encoder(model, feats, extra)
    model.readout_log = [{"step": i, "readout": v} for i, v in enumerate(losses) if i % 25 == 0 or i == len(losses) - 1]


def _fix_frame_shape(model: BehaviorVLA, data: BehaviorSequences) -> None:
    """Check a frame-reading flow's demos and fix its frame size to theirs (where not fixed already)."""
    if model.flow_reads_pixels:
        check_frame_data(model, data)
        if model.flow.image_shape is None:
            model.flow.set_image_shape(*data.image_shape)


def pretrain_shared_frame_encoder(model: BehaviorVLA, data: BehaviorSequences, embed: Any, *,
                                  pretrain_frames: tuple[Any, Any] | None = None) -> PretrainedFrameEncoder:
    """Pretrain ``model``'s frame encoder alone (:func:`pretrain_frame_encoder`), to share (ours).

    ``model``: a frame-reading configuration with ``flow_image_pretrain`` > 0; its flow is left
    untrained, so only the returned :class:`PretrainedFrameEncoder` is meant to be kept. Built as the
    table's plain ``flow`` row (no VBE, no PBD), it is exactly that row's own pretraining, so the
    ``flow`` row trained on a copy equals the one that pretrained itself.
    """
    cfg = model.config
    if not (model.flow_reads_pixels and cfg.flow_image_pretrain):
        raise ConfigError("BehaviorVLAConfig.flow_image_pretrain", cfg.flow_image_pretrain,
                                     "a shared frame encoder needs a frame-reading flow (flow_obs='pixels' or "
                                     "'pixels+state') with flow_image_pretrain > 0")
    _fix_frame_shape(model, data)
    _pretrain_logged(model, stage2_features(model, data, embed), pretrain_frames)
    return PretrainedFrameEncoder.from_model(model, 0 if pretrain_frames is None else len(pretrain_frames[0]))


def train_stage2(model: BehaviorVLA, data: BehaviorSequences, embed: Any, *,
                 pretrain_frames: tuple[Any, Any] | None = None,
                 frame_encoder: PretrainedFrameEncoder | None = None) -> list[dict[str, float]]:
    """Train the flow policy and the PBD (and the frame context) by eq. 17; returns the loss log.

    AdamW at a constant rate (appendix B.2.2), gradient clip, a progress bar; deterministic for a
    given ``config.seed``. A frame-reading flow's frame size is fixed here to the demos' (where not
    fixed already). ``pretrain_frames``: extra labelled frames for the frame encoder's pretraining
    (:func:`pretrain_frame_encoder`'s ``extra``; only with ``flow_image_pretrain``).
    ``frame_encoder``: a :class:`PretrainedFrameEncoder` pretrained under this config's
    :data:`FRAME_ENCODER_RECIPE`, copied in place of the pretraining (``pretrain_frames`` then unused).
    """
    from tqdm.auto import tqdm

    cfg = model.config
    _fix_frame_shape(model, data)
    pretrains = model.flow_reads_pixels and cfg.flow_image_pretrain
    if pretrain_frames is not None and not pretrains:
        raise ConfigError("BehaviorVLAConfig.flow_image_pretrain", cfg.flow_image_pretrain,
                                     "pretrain_frames were given, but this model pretrains no frame encoder")
    if frame_encoder is not None and not pretrains:
        raise ConfigError("BehaviorVLAConfig.flow_image_pretrain", cfg.flow_image_pretrain,
                                     "a shared frame_encoder was given, but this model pretrains no frame encoder")
    if frame_encoder is not None and pretrain_frames is not None:
        raise PolicyInputError("give frame_encoder (a pretrained encoder to copy) or pretrain_frames (frames to pretrain "
                         "on), not both")
    if frame_encoder is not None:
        frame_encoder.load_into(model)  # checked before the features are built: a mismatch costs nothing
    feats = stage2_features(model, data, embed)
    if pretrains:
        if frame_encoder is None:
            _pretrain_logged(model, feats, pretrain_frames)
        if cfg.flow_image_frozen:
            model.flow.image_encoder.requires_grad_(False)
    n = len(feats["obs"])
    gen = torch.Generator().manual_seed(cfg.seed)
    params = model.trainable_parameters()
    opt = torch.optim.AdamW(params, lr=cfg.lr, weight_decay=cfg.weight_decay)
    log: list[dict[str, float]] = []
    model.train()
    if model.stage1 is not None:
        model.stage1.model.eval()
    bar = tqdm(range(cfg.steps), desc=f"stage 2 ({cfg.name})", disable=not cfg.progress)
    for step in bar:
        idx = torch.randint(0, n, (min(cfg.batch_size, n),), generator=gen)
        losses = stage2_loss(model, feats, idx, gen)
        opt.zero_grad(set_to_none=True)
        losses["loss"].backward()
        torch.nn.utils.clip_grad_norm_(params, cfg.grad_clip)
        opt.step()
        if step % 25 == 0 or step == cfg.steps - 1:
            row = {"step": step, **{k: float(v.detach()) for k, v in losses.items()}}
            log.append(row)
            bar.set_postfix(loss=f"{row['loss']:.3f}")
    model.eval()
    model.log = log
    return log
