"""The training loop shared by `motionlm pretrain`, `motionlm finetune` and DAgger rounds.

    cfg = TrainConfig(max_steps=2000)
    result = train(cfg, "data/highway", "runs/pre")                      # pre-training
    result = train(TrainConfig.finetune_defaults(), "data/highway", "runs/ft",
                   init="runs/pre", mode="finetune")                     # good driving only
    result = train(cfg, "data/highway", "runs/pre", resume=True)          # continue bit-exactly

One step: a batch of windows (tokenised under no_grad, in the loader worker by default) ->
teacher-forced logits -> next-token cross-entropy over valid targets (optionally only the
centre agent, slot 0) -> AdamW (no weight decay on biases, norms and embeddings) with linear
warm-up then cosine / linear decay -> gradient clipping. CPU runs are fp32 and bit-reproducible;
CUDA runs use bf16 autocast.

Extension points:
- `sources`: extra (Dataset, centre filter) pairs, concatenated with `data_dir` (DAgger rounds
  pass their aggregate datasets here; see `motionlm.train.data.Source`).
- `batch_transform(model, tokenizer, batch) -> (input_tokens, target_tokens, target_valid)`
  replaces teacher forcing (CAT-K, `motionlm.train.catk`): the model is fed `input_tokens` and
  the loss is computed here against `target_tokens`.

Distributed: under `torchrun`, the process group comes from the environment (gloo on CPU,
NCCL on CUDA), each rank gets batch_size / world_size samples of every global batch, the loss
is normalised by the *global* number of target tokens (so gradients equal a single-process
step's), and rank 0 alone logs, validates and saves (with barriers around saves).
"""

from __future__ import annotations

import logging
import math
import os
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch

from motionlm.checkpoint import (
    CHECKPOINTS,
    LAST,
    TRAINING_STATE,
    CheckpointError,
    capture_rng_state,
    load_pretrained,
    load_training_state,
    load_weights,
    pretrained_dir,
    resolve_checkpoint,
    restore_rng_state,
    save_checkpoint,
)
from motionlm.config import ConfigError, save_json, to_dict
from motionlm.device import pick_device
from motionlm.features import FeatureConfig, agent_feature_width, map_feature_width
from motionlm.model import ModelConfig, MotionLM
from motionlm.scene import GOOD_DRIVERS
from motionlm.selection import GoodDrivingConfig
from motionlm.train.data import (
    PerturbConfig,
    Source,
    StepBatchSampler,
    WindowData,
    WindowError,
    WindowIndex,
    check_good_labels,
    interaction_mask,
    make_loader,
    open_sources,
    oversample,
)
from motionlm.train.metrics_log import MetricsWriter, ProgressBar, TrainWindow, plot_losses
from motionlm.train.step import (
    BatchTransform,
    StepSettings,
    TrainStep,
    model_inputs,
    step_weights,
    token_loss,
)
from motionlm.train.validation import constant_velocity, val_batches, validate

# Names the rest of the project and the tests import from here; the step, metrics and
# validation pieces live in motionlm.train.step / .metrics_log / .validation.
__all__ = [
    "DEFAULTS_BEFORE_RECIPE",
    "BatchTransform",
    "DistInfo",
    "MetricsWriter",
    "TrainConfig",
    "TrainResult",
    "constant_velocity",
    "init_distributed",
    "lr_lambda",
    "model_inputs",
    "param_groups",
    "plot_losses",
    "resolve_threads",
    "step_weights",
    "sync_model_config",
    "token_loss",
    "train",
    "validate",
]

log = logging.getLogger(__name__)


def _default_model() -> ModelConfig:
    preset = getattr(ModelConfig, "preset", None)
    return preset("default") if callable(preset) else ModelConfig()


@dataclass(frozen=True)
class TrainConfig:
    """Everything a training run depends on; saved as RUN/config.json."""

    model: ModelConfig = field(default_factory=_default_model)
    """Model size; vocab / agents / horizon are synchronised from `features` and the tokenizer."""
    features: FeatureConfig = field(default_factory=lambda: FeatureConfig(start_delta="velocity"))
    """How windows are cut (saved with every checkpoint). Pre-training defaults to tokens
    relative to the current velocity (`start_delta="velocity"`: a zero-change token keeps the
    current speed), the recipe behind the README's results; FeatureConfig's own default stays
    "past" (MotionLM's Verlet start), which checkpoints saved without the key were trained on."""
    tokenizer: dict[str, Any] = field(default_factory=lambda: {"kind": "verlet"})
    """Tokenizer config for motionlm.tokenizer.build_tokenizer (ignored when starting from a checkpoint)."""
    seed: int = 0
    lr: float = 1e-3
    """Peak learning rate (after warm-up)."""
    weight_decay: float = 0.05
    warmup_steps: int = 100
    max_steps: int = 1500
    """Default measured on data/highway500 (1 thread, shared 2-core machine): 1.2-1.7 steps/s,
    so 1500 steps of batch 32 take 15-20 min; 400 steps already beat constant velocity."""
    schedule: Literal["cosine", "linear"] = "cosine"
    min_lr_ratio: float = 0.05
    """The schedule decays to lr * min_lr_ratio at max_steps."""
    batch_size: int = 32
    """Global batch (split across DDP ranks)."""
    grad_clip: float = 1.0
    """Max global gradient norm (0 disables clipping)."""
    label_smoothing: float = 0.0
    log_every: int = 10
    eval_every: int = 500
    """Validate every N steps (and at the end); 0 only at the end."""
    save_every: int = 500
    """Checkpoint every N steps (and at the end)."""
    keep_last: int = 3
    """Checkpoints to keep (0 keeps all)."""
    val_fraction: float = 0.1
    """Share of scenes held out for validation."""
    val_windows: int = 256
    """Held-out windows for teacher-forced NLL / accuracy."""
    val_rollout_windows: int = 32
    """Held-out windows (full 8 s future of the centre agent) for sampled minADE / minFDE."""
    val_rollouts: int = 16
    val_modes: int = 6
    val_top_p: float = 0.95
    device: str = "auto"
    num_workers: int = 1
    """DataLoader worker processes (0: load in the main process)."""
    tokenize_in: Literal["worker", "main"] = "worker"
    window_stride: int = 10
    """Scene steps between window start times (10 = 1 s)."""
    window_start_step: int | None = None
    """First window start (scene step) in each scene; None = history_steps (a full history).
    0 adds windows with a partial history: what the policy sees in an episode's first second,
    when highway-env's spawn conflicts ask for the hardest braking."""
    oversample_interactions: int = 3
    """Training windows in which the centre agent brakes (>= 3 m/s within 3 s) or moves
    sideways (>= 1.5 m) appear this many times per epoch (1 = uniform; 3 in pre-training and 4
    in fine-tuning by default). Highway logs are mostly steady cruising; the rare braking
    windows are what closed-loop safety depends on."""
    min_future_tokens: int = 8
    good_labels: tuple[str, ...] = GOOD_DRIVERS
    """Driver labels treated as good driving (fine-tuning centre agents, mode "label")."""
    good_driving: GoodDrivingConfig = field(default_factory=GoodDrivingConfig)
    """How fine-tuning picks its good drivers (`motionlm.selection`): "auto" (default) selects
    by `good_labels` in scenes with driver labels (simulated: highway-env runs select as they
    always did) and by log rules (vehicle, smooth, no box overlap, on a lane) in real logs,
    whose drivers are all "logged". Runs recorded before this key existed resume as "label"."""
    centre_agents: Literal["auto", "all", "good"] = "auto"
    """Which agents become centre agents; auto = all for pretrain, good for finetune."""
    loss_agents: Literal["all", "centre"] = "all"
    """Loss on every modeled agent, or on the centre agent (slot 0) only."""
    step_weight_halflife_s: float | None = None
    """None: every future token weighs the same in the training loss. A value h: token t
    (at t * token_dt s) weighs 2 ** -(t * token_dt / h). In closed loop the ego executes only
    the first 0.5 s of each plan; fine-tuned models plan to brake later than the data does
    (eval.open_loop.closing_response at 0.5 s vs 4 s) and this puts the loss where the
    executed tokens are. The validation loss stays unweighted."""
    ego_history_dropout: float = 0.0
    """Share of training windows in which the centre agent's past is removed (only its state at
    t0 stays; ChauffeurNet's past-motion dropout): the future must then come from the current
    state and the scene, not from extrapolating the history. Validation windows keep theirs."""
    ego_perturb: float = 0.0
    """Share of training windows whose centre agent is moved sideways (up to
    `ego_perturb_lateral_m`) and turned (up to `ego_perturb_yaw_rad`) with a target that
    steers back onto its logged path within `ego_perturb_blend_s` (ChauffeurNet's trajectory
    perturbation): logged drivers never drift, so without it the model has no example of
    recovering from the small heading errors closed-loop tracking leaves. Validation windows
    are not perturbed."""
    ego_perturb_lateral_m: float = 1.0
    ego_perturb_yaw_rad: float = 0.03
    ego_perturb_blend_s: float = 2.0
    freeze_encoder: bool = False
    encoder_lr_scale: float = 1.0
    """Multiplier on the encoder's learning rate (fine-tuning)."""
    catk: bool = False
    """Closed-loop CAT-K fine-tuning (motionlm.train.catk provides the batch transform)."""
    catk_top_k: int = 32
    num_threads: int = 0
    """torch intra-op threads of the training process. 0 = auto: the cores left after the
    DataLoader workers (at least 1), so a 2-core machine with 1 loader worker trains on 1
    thread. Measured here: 2 threads beside a busy worker ran up to 10x slower than 1
    (OpenMP threads spin while waiting for a core that is taken)."""
    progress: bool = True
    """tqdm progress bar on rank 0."""

    @property
    def perturb(self) -> PerturbConfig:
        return PerturbConfig(
            share=self.ego_perturb,
            lateral_m=self.ego_perturb_lateral_m,
            yaw_rad=self.ego_perturb_yaw_rad,
            blend_s=self.ego_perturb_blend_s,
        )

    def __post_init__(self) -> None:
        for name in ("max_steps", "batch_size", "log_every", "oversample_interactions"):
            if getattr(self, name) < 1:
                raise ConfigError(f"config key {name!r} must be >= 1, got {getattr(self, name)}")
        for name in ("warmup_steps", "eval_every", "save_every", "keep_last", "num_workers"):
            if getattr(self, name) < 0:
                raise ConfigError(f"config key {name!r} must be >= 0, got {getattr(self, name)}")
        if self.lr <= 0:
            raise ConfigError(f"config key 'lr' must be positive, got {self.lr}")
        if not 0.0 <= self.label_smoothing < 1.0:
            raise ConfigError(
                f"config key 'label_smoothing' must be in [0, 1), got {self.label_smoothing}"
            )
        if not 0.0 <= self.ego_history_dropout < 1.0:
            raise ConfigError(
                f"config key 'ego_history_dropout' must be in [0, 1), got {self.ego_history_dropout}"
            )
        try:
            _ = self.perturb
        except WindowError as e:
            raise ConfigError(f"config keys 'ego_perturb*': {e}") from None
        if self.encoder_lr_scale < 0:
            raise ConfigError("config key 'encoder_lr_scale' must be >= 0")
        if self.step_weight_halflife_s is not None and not self.step_weight_halflife_s > 0:
            raise ConfigError(
                "config key 'step_weight_halflife_s' must be > 0 or null, got "
                f"{self.step_weight_halflife_s}"
            )
        try:
            check_good_labels(self.good_labels)
        except WindowError as e:
            raise ConfigError(f"config key 'good_labels': {e}") from None

    @classmethod
    def finetune_defaults(cls) -> TrainConfig:
        """Defaults of `motionlm finetune` (and of DAgger's fine-tuning rounds): the
        pre-training defaults with a lower lr and a shorter schedule, the loss on the centre
        agent, interaction windows 4x, windows from a scene's first step (the partial
        histories a policy sees in an episode's first second) and the encoder at the full lr."""
        return cls(
            lr=3e-4,
            warmup_steps=50,
            max_steps=500,
            loss_agents="centre",
            oversample_interactions=4,
            window_start_step=0,
            encoder_lr_scale=1.0,
            eval_every=250,
            save_every=250,
        )


# The defaults that changed when the recipe behind the README's results became the default,
# as they were before. A run's config.json records every key TrainConfig had when it was
# written; `--resume` of a run recorded before a key existed takes the key from here, so the
# run continues as it was trained (motionlm.train.pretrain.resolve_config).
DEFAULTS_BEFORE_RECIPE: dict[str, dict[str, Any]] = {
    "pretrain": {
        "oversample_interactions": 1,
        "features": {"start_delta": "past"},
        "good_driving": {"mode": "label"},
    },
    "finetune": {
        "oversample_interactions": 1,
        "window_start_step": None,
        "encoder_lr_scale": 0.1,
        "features": {"start_delta": "past"},
        "good_driving": {"mode": "label"},
    },
}


@dataclass(frozen=True)
class TrainResult:
    run_dir: Path
    step: int
    checkpoint: Path
    train_loss: float  # mean loss over the last log interval
    val: dict[str, float]  # the last validation metrics (empty without held-out scenes)
    num_parameters: int


# ----------------------------------------------------------------------------- helpers


@dataclass(frozen=True)
class DistInfo:
    rank: int = 0
    world_size: int = 1
    local_rank: int = 0

    @property
    def enabled(self) -> bool:
        return self.world_size > 1

    @property
    def main(self) -> bool:
        return self.rank == 0


def init_distributed(device_name: str) -> tuple[DistInfo, torch.device]:
    """Process group from torchrun's environment (gloo on CPU, NCCL on CUDA); else 1 process."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    device = pick_device(device_name)
    if world <= 1:
        return DistInfo(), device
    import torch.distributed as dist

    rank, local = int(os.environ["RANK"]), int(os.environ.get("LOCAL_RANK", "0"))
    if device.type == "cuda":
        device = torch.device("cuda", local)
        torch.cuda.set_device(device)
    if not dist.is_initialized():
        dist.init_process_group(backend="nccl" if device.type == "cuda" else "gloo")
    if rank != 0:  # rank 0 speaks for the run
        logging.getLogger("motionlm").setLevel(logging.WARNING)
    return DistInfo(rank, world, local), device


def _barrier(d: DistInfo) -> None:
    if d.enabled:
        torch.distributed.barrier()


def sync_model_config(model: ModelConfig, features: FeatureConfig, tokenizer: Any) -> ModelConfig:
    """Set the model's vocabulary, agent count, horizon and history from tokenizer + features."""
    want = {
        "vocab_size": tokenizer.vocab_size,
        "num_modeled": features.num_modeled,
        "future_tokens": features.future_tokens,
        "history_len": features.history_steps + 1,
        "max_agents": max(model.max_agents, features.num_modeled),
        "agent_features": agent_feature_width(features.agent_types),
        "map_features": map_feature_width(features.map_kinds),
    }
    names = set(getattr(model, "__dataclass_fields__", {}))
    changes = {k: v for k, v in want.items() if k in names and getattr(model, k) != v}
    if changes:
        log.info("model config synchronised with features/tokenizer: %s", changes)
        model = replace(model, **changes)
    return model


def _is_encoder(name: str) -> bool:
    return name.split(".", 1)[0] in ("encoder", "scene_encoder")


def param_groups(
    model: torch.nn.Module, lr: float, weight_decay: float, encoder_lr_scale: float
) -> list[dict[str, Any]]:
    """AdamW groups: decay on weight matrices only (not biases, norms, embeddings, queries)."""
    no_decay_types = (torch.nn.LayerNorm, torch.nn.Embedding, torch.nn.GroupNorm)
    rms = getattr(torch.nn, "RMSNorm", None)
    if rms is not None:
        no_decay_types = (*no_decay_types, rms)
    owner: dict[str, torch.nn.Module] = {}
    for mname, mod in model.named_modules():
        for pname, _ in mod.named_parameters(recurse=False):
            owner[f"{mname}.{pname}" if mname else pname] = mod
    groups: dict[tuple[bool, bool], list[torch.nn.Parameter]] = {}
    for name, p in model.named_parameters():
        if not p.requires_grad:
            continue
        leaf = name.rsplit(".", 1)[-1]
        decay = (
            p.dim() >= 2
            and not isinstance(owner.get(name), no_decay_types)
            and not any(s in leaf for s in ("emb", "query", "queries", "latent", "bos", "pos"))
        )
        groups.setdefault((decay, _is_encoder(name)), []).append(p)
    out = []
    for (decay, enc), params in sorted(groups.items()):
        scale = encoder_lr_scale if enc else 1.0
        out.append(
            {
                "params": params,
                "lr": lr * scale,
                "weight_decay": weight_decay if decay else 0.0,
                "name": f"{'encoder' if enc else 'decoder'}/{'decay' if decay else 'no_decay'}",
            }
        )
    return out


def lr_lambda(cfg: TrainConfig) -> Callable[[int], float]:
    """Multiplier of the peak lr at a step: linear warm-up, then cosine / linear decay."""
    warm, total, floor = cfg.warmup_steps, cfg.max_steps, cfg.min_lr_ratio
    schedule = cfg.schedule

    def f(step: int) -> float:
        if warm and step < warm:
            return (step + 1) / warm
        frac = min(max((step - warm) / max(total - warm, 1), 0.0), 1.0)
        if schedule == "cosine":
            return floor + (1 - floor) * 0.5 * (1 + math.cos(math.pi * frac))
        return floor + (1 - floor) * (1 - frac)

    return f


# ----------------------------------------------------------------------------- train


def train(
    cfg: TrainConfig,
    data_dir: str | os.PathLike | Sequence[str | os.PathLike] | None,
    out_dir: str | os.PathLike,
    init: str | os.PathLike | None = None,
    resume: bool = False,
    mode: Literal["pretrain", "finetune"] = "pretrain",
    sources: Sequence[Source] | None = None,
    batch_transform: BatchTransform | None = None,
    stop_at: int | None = None,
) -> TrainResult:
    """Train (or continue) a run in `out_dir`. See the module docstring.

    `stop_at`: stop after this many steps (checkpointing there) as if interrupted, without
    changing the schedule, which always spans `cfg.max_steps`; `resume=True` continues.
    """
    threads = torch.get_num_threads()
    torch.set_num_threads(resolve_threads(cfg))
    try:
        return _train(cfg, data_dir, out_dir, init, resume, mode, sources, batch_transform, stop_at)
    finally:
        torch.set_num_threads(threads)


def resolve_threads(cfg: TrainConfig) -> int:
    """Intra-op threads for this process (see TrainConfig.num_threads)."""
    if cfg.num_threads > 0:
        return cfg.num_threads
    cores = (
        len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1
    )
    world = int(os.environ.get("WORLD_SIZE", "1"))
    return max(1, cores // max(1, world) - cfg.num_workers)


@dataclass(frozen=True)
class _Start:
    """Where a run starts: tokenizer, features, model config and weights, and for a resumed
    run its step and training state (optimizer, scheduler, RNG)."""

    tokenizer: Any
    features: FeatureConfig
    model_cfg: ModelConfig
    weights: Path | None = None
    step: int = 0
    state: dict[str, Any] | None = None
    state_file: Path | None = None


def _starting_point(
    cfg: TrainConfig, run: Path, init: str | os.PathLike | None, resume: bool
) -> _Start:
    """From the run (resume), a checkpoint (init) or the config; checks features / tokenizer."""
    from motionlm.tokenizer import build_tokenizer

    if resume:
        if not (run / CHECKPOINTS / LAST).is_file():
            raise WindowError(f"--resume: {run} has no checkpoint ({CHECKPOINTS}/{LAST} missing)")
        ckpt = resolve_checkpoint(run)
        pre = load_pretrained(ckpt)
        state = load_training_state(ckpt)
        start = _Start(
            pre.tokenizer,
            pre.features,
            pre.model_cfg,
            pretrained_dir(ckpt) / "model.safetensors",
            int(state["step"]),
            state,
            ckpt / TRAINING_STATE / "state.pt",
        )
        log.info("resuming %s at step %d", run, start.step)
    elif init is not None:
        pre = load_pretrained(init)
        weights = pretrained_dir(init) / "model.safetensors"
        start = _Start(pre.tokenizer, pre.features, pre.model_cfg, weights)
        log.info("initialised from %s", pre.path)
    else:
        tokenizer = build_tokenizer(dict(cfg.tokenizer))
        model_cfg = sync_model_config(cfg.model, cfg.features, tokenizer)
        start = _Start(tokenizer, cfg.features, model_cfg)
    features, tokenizer = start.features, start.tokenizer
    unset = (FeatureConfig(), TrainConfig().features)  # features no override has touched
    if (resume or init is not None) and cfg.features not in (features, *unset):
        raise ConfigError(
            f"features.* overrides ({cfg.features}) do not apply: the features come from "
            f"the checkpoint ({features}); pretrain a new model to change them"
        )
    if abs(tokenizer.token_dt - features.token_dt) > 1e-6:
        raise ConfigError(
            f"tokenizer token_dt={tokenizer.token_dt} does not match features.token_dt={features.token_dt}"
        )
    return start


def _seed(seed: int) -> None:
    """Seed every global RNG the run may draw from (Python, NumPy, torch)."""
    import random

    random.seed(seed)
    np.random.seed(seed)  # noqa: NPY002 (libraries may use the global state)
    torch.manual_seed(seed)


@dataclass(frozen=True)
class _Data:
    sources: list[Source]
    train_ix: WindowIndex
    val_ix: WindowIndex
    train: WindowData
    sampler: StepBatchSampler


def _training_data(
    cfg: TrainConfig,
    mode: str,
    data_dir: str | os.PathLike | Sequence[str | os.PathLike] | None,
    sources: Sequence[Source] | None,
    tokenizer: Any | None,
    start_step: int,
    dist_info: DistInfo,
) -> _Data:
    """Windows of `data_dir` + `sources`, split into train / val; the train windows
    (interaction windows oversampled, tokenised by `tokenizer` unless None) and their sampler."""
    features = cfg.features
    centre = (
        cfg.centre_agents
        if cfg.centre_agents != "auto"
        else ("good" if mode == "finetune" else "all")
    )
    dirs = (
        []
        if data_dir is None
        else ([data_dir] if isinstance(data_dir, str | os.PathLike) else list(data_dir))
    )
    all_sources = open_sources(dirs, centre, cfg.good_labels, cfg.good_driving) + list(
        sources or []
    )
    if not all_sources:
        raise WindowError("train: no data (give data_dir or sources)")
    index = WindowIndex.build(
        all_sources, features, cfg.window_stride, cfg.min_future_tokens, cfg.window_start_step
    )
    train_ix, val_ix = index.split(cfg.val_fraction, cfg.seed)
    if cfg.oversample_interactions > 1:
        hot = interaction_mask(train_ix, features)
        train_ix = oversample(train_ix, hot, cfg.oversample_interactions)
        log.info(
            "oversampling %d interaction windows (%.1f%%) x%d",
            int(hot.sum()),
            100.0 * hot.mean(),
            cfg.oversample_interactions,
        )
    log.info(
        "windows: %d train (%d scenes), %d val (%d scenes)",
        len(train_ix),
        train_ix.num_scenes(),
        len(val_ix),
        val_ix.num_scenes(),
    )
    data = WindowData(
        train_ix,
        features,
        tokenizer,
        ego_history_dropout=cfg.ego_history_dropout,
        seed=cfg.seed,
        perturb=cfg.perturb,
    )
    sampler = StepBatchSampler(
        len(data),
        cfg.batch_size,
        cfg.seed,
        start_step,
        dist_info.rank,
        dist_info.world_size,
        max_steps=cfg.max_steps,
    )
    return _Data(all_sources, train_ix, val_ix, data, sampler)


def _build_model(
    cfg: TrainConfig, start: _Start, device: torch.device, batch_transform: BatchTransform | None
) -> tuple[MotionLM, BatchTransform | None]:
    """The model on `device` with its starting weights and frozen parts; under CAT-K also the
    CAT-K batch transform (unless one was given)."""
    model = MotionLM(start.model_cfg)
    if start.weights is not None:
        load_weights(model, start.weights)
    model.to(device)
    if cfg.freeze_encoder:
        for name, p in model.named_parameters():
            if _is_encoder(name):
                p.requires_grad_(False)
    if cfg.catk:
        from motionlm.train.catk import CatkConfig, CatkTransform, freeze_for_catk

        catk_cfg = CatkConfig(top_k=cfg.catk_top_k)
        freeze_for_catk(model, catk_cfg)  # attention layers + head only, as CAT-K
        if batch_transform is None:
            batch_transform = CatkTransform(catk_cfg)
    return model, batch_transform


def _optimiser(
    cfg: TrainConfig, model: torch.nn.Module, start: _Start
) -> tuple[torch.optim.Optimizer, torch.optim.lr_scheduler.LambdaLR]:
    """AdamW + the lr schedule, with their state restored when resuming."""
    groups = param_groups(model, cfg.lr, cfg.weight_decay, cfg.encoder_lr_scale)
    opt = torch.optim.AdamW(groups, lr=cfg.lr, betas=(0.9, 0.95))
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lr_lambda(cfg))
    if start.state is not None:
        try:
            opt.load_state_dict(start.state["optimizer"])
            sched.load_state_dict(start.state["scheduler"])
        except (ValueError, KeyError, TypeError) as e:
            raise CheckpointError(
                f"{start.state_file}: optimizer / scheduler state does not fit this model: {e}"
            ) from None
    return opt, sched


def _info_record(
    step: int, model: torch.nn.Module, d: _Data, mode: str, world_size: int
) -> dict[str, Any]:
    """The "info" record that opens a run's (or a resumed run's) metrics.jsonl."""
    return {
        "kind": "info",
        "step": step,
        "num_parameters": sum(p.numel() for p in model.parameters()),
        "trainable_parameters": sum(p.numel() for p in model.parameters() if p.requires_grad),
        "train_windows": len(d.train_ix),
        "val_windows": len(d.val_ix),
        "mode": mode,
        "world_size": world_size,
        # which bytes this run trained on (motionlm.dataset.fingerprint)
        "data": [
            {"source": src.label, "fingerprint": src.dataset.fingerprint}
            for src in d.sources
            if hasattr(src.dataset, "fingerprint")
        ],
    }


def _save(
    run: Path,
    step: int,
    model: torch.nn.Module,
    start: _Start,
    opt: torch.optim.Optimizer,
    sched: torch.optim.lr_scheduler.LRScheduler,
    d: _Data,
    cfg: TrainConfig,
    mode: str,
    dist_info: DistInfo,
) -> Path:
    """Checkpoint at `step` (rank 0, between barriers); returns the checkpoint's path."""
    _barrier(dist_info)
    if dist_info.main:
        save_checkpoint(
            run,
            step,
            model,
            start.tokenizer,
            start.features,
            opt,
            sched,
            capture_rng_state(),
            {
                "epoch": d.sampler.epoch_of(step),
                "sample_position": step * cfg.batch_size,
                "mode": mode,
                "seed": cfg.seed,
            },
            keep_last=cfg.keep_last or None,
        )
    _barrier(dist_info)
    return resolve_checkpoint(run)


def _train(
    cfg: TrainConfig,
    data_dir: str | os.PathLike | Sequence[str | os.PathLike] | None,
    out_dir: str | os.PathLike,
    init: str | os.PathLike | None,
    resume: bool,
    mode: str,
    sources: Sequence[Source] | None,
    batch_transform: BatchTransform | None,
    stop_at: int | None,
) -> TrainResult:
    dist_info, device = init_distributed(cfg.device)
    main, run = dist_info.main, Path(out_dir)
    if main:
        run.mkdir(parents=True, exist_ok=True)
    _barrier(dist_info)

    # Setup, in a fixed order: everything that draws random numbers comes after `_seed`, and
    # a resumed run's RNG state is restored only once all of it is done.
    start = _starting_point(cfg, run, init, resume)
    tokenizer, features = start.tokenizer, start.features
    cfg = replace(cfg, model=start.model_cfg, features=features, tokenizer=tokenizer.to_dict())
    if main:
        save_json(
            {"mode": mode, "init": str(init) if init else None, **to_dict(cfg)}, run / "config.json"
        )
    _seed(cfg.seed)
    tok_in_worker = cfg.tokenize_in == "worker" and batch_transform is None
    d = _training_data(
        cfg, mode, data_dir, sources, tokenizer if tok_in_worker else None, start.step, dist_info
    )
    model, batch_transform = _build_model(cfg, start, device, batch_transform)
    info = _info_record(start.step, model, d, mode, dist_info.world_size)
    if main:
        log.info(
            "model: %d parameters (%d trainable)",
            info["num_parameters"],
            info["trainable_parameters"],
        )
    opt, sched = _optimiser(cfg, model, start)
    net: torch.nn.Module = model
    if dist_info.enabled:
        net = torch.nn.parallel.DistributedDataParallel(model)
    val_data = WindowData(d.val_ix, features, tokenizer)
    val_nll, val_roll = (
        val_batches(d.val_ix, val_data, tokenizer, cfg, features) if main else ([], [])
    )
    metrics = MetricsWriter(run / "metrics.jsonl", main, start.step if resume else None)
    metrics.write(info)
    if start.state is not None:
        restore_rng_state(start.state["rng"])  # last: nothing above may consume RNG after this

    loader = make_loader(d.train, d.sampler, cfg.num_workers)
    it = iter(loader)
    bar = ProgressBar(cfg.progress and main, cfg.max_steps, start.step, mode)
    settings = StepSettings(
        num_modeled=features.num_modeled,
        loss_agents=cfg.loss_agents,
        label_smoothing=cfg.label_smoothing,
        grad_clip=cfg.grad_clip,
        token_weight=step_weights(
            cfg.step_weight_halflife_s, features.future_tokens, features.token_dt, device
        ),
        world_size=dist_info.world_size,
        batch_transform=batch_transform,
    )
    train_step = TrainStep(model, net, opt, sched, tokenizer, settings, device)
    window = TrainWindow()
    last_val: dict[str, float] = {}
    last_loss = float("nan")
    ckpt_path: Path | None = None
    net.train()
    step = start.step
    end = cfg.max_steps if stop_at is None else min(stop_at, cfg.max_steps)
    while step < end:
        t0 = time.perf_counter()
        batch = next(it)
        t1 = time.perf_counter()
        result = train_step(batch)
        step += 1
        window.add(result, t1 - t0, time.perf_counter() - t0)
        last_loss = result.loss
        bar.update(last_loss)
        if step % cfg.log_every == 0 or step == end:
            lr = opt.param_groups[-1]["lr"]
            metrics.write(window.record(step, d.sampler.epoch_of(step - 1), lr))
        eval_now = (cfg.eval_every and step % cfg.eval_every == 0) or step == cfg.max_steps
        if main and eval_now and (val_nll or val_roll):
            last_val = validate(model, tokenizer, val_nll, val_roll, cfg, features, device, step)
            metrics.write({"kind": "val", "step": step, **last_val})
            log.info("step %d validation: %s", step, {k: round(v, 4) for k, v in last_val.items()})
        if (cfg.save_every and step % cfg.save_every == 0) or step == end:
            ckpt_path = _save(run, step, model, start, opt, sched, d, cfg, mode, dist_info)
    bar.close()
    if ckpt_path is None:  # resumed at max_steps: nothing to do
        ckpt_path = resolve_checkpoint(run)
    if main:
        plot_losses(metrics.history, run / "loss.png")
    del it, loader
    return TrainResult(run, step, ckpt_path, last_loss, last_val, info["num_parameters"])
