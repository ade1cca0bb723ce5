"""Training configuration: one frozen dataclass tree with named presets.

``python -m sva_jax.train --preset demo`` starts from :func:`preset` and every
field below is a flag (``--optim.lr 3e-4``, ``--data.demos 20``, ...) except
the model config fields that the model's family fills in from ``data``,
``vae``, ``text`` and ``bf16`` (:mod:`sva_jax.models.families`). Presets:

* ``tiny``: seconds-per-stage shapes for tests (32x32 frames, 2+2 frame windows).
* ``demo``: the built-in default; all three stages on a 2-core CPU in about 15 minutes.
* ``gpu``: one H100 (128x128 frames, 8x8x16 latents, a 512-wide 8+8 block transformer).
* ``paper``: UVA's base size (768 wide, 12+12 blocks), batch 256, long schedules.

A config is saved as ``config.json`` in its run folder; :func:`to_json` /
:func:`from_json` are the only (de)serializers, so a run folder always says
exactly what produced it.
"""

from __future__ import annotations

import dataclasses
import json
import types
import typing
from typing import Annotated, Any, Literal

import tyro

from sva_jax.models import families
from sva_jax.models.diffusion import DiffusionConfig
from sva_jax.models.diffusion_policy import DPConfig
from sva_jax.models.heads import ActionHeadConfig, HeadConfig
from sva_jax.models.sva import SVAConfig
from sva_jax.models.text import TextConfig
from sva_jax.models.transformer import TransformerConfig
from sva_jax.models.vae import VAEConfig

CONFIG_FORMAT = "sva_jax.train_config/2"
CONFIG_FORMATS = ("sva_jax.train_config/1", CONFIG_FORMAT)  # readable; older ones go through upgrade()
STAGES = families.STAGES
STAGE_FIELDS = {"vae": "vae_stage", "pretrain": "pretrain", "finetune": "finetune"}  # TrainConfig's field of each
PresetName = Literal["tiny", "demo", "gpu", "paper"]
PRESETS = typing.get_args(PresetName)


@dataclasses.dataclass(frozen=True)
class DataConfig:
    """Where windows come from; the dataset is generated with the scripted expert when missing."""

    suite: str = "tiny"
    data_dir: str | None = None  # None: data/{suite}-{image_size}px-{demos}demos[-after{after_success}]
    demos: int = 50  # successful demos per task when generating (LIBERO: 50)
    valid: int = 5  # of which held out (mask/valid) for evaluation
    image_size: int = 128  # frames and trace images, square
    max_episode_steps: int | None = None  # cap on generated episode length (None: each task's limit)
    # control steps the generated demos go on after their first success (data.generate's after_success: the
    # expert goes on with its plan, then holds still); a folder generated with another value is refused
    after_success: int = 0
    actionless_tasks: tuple[str, ...] = ()  # tasks (or whole suites, e.g. libero90) used as video only (LIBERO-90's role)
    exclude_tasks: tuple[str, ...] = ()  # tasks (or suites) not trained on at all (unseen-task experiments)
    extra_video: tuple[str, ...] = ()  # more HDF5 files used as actionless video (e.g. another embodiment)
    # other embodiments (sva_jax.sim.scene.EMBODIMENTS, e.g. "hand") whose scripted video of the trained tasks is
    # generated with the robot's demos and used as actionless video, like extra_video
    embodiment_video: tuple[str, ...] = ()
    history: int = 4  # h' frames
    future: int = 4  # h frames
    stride: int = 4  # control steps between frames
    chunk: int = 16  # actions per window
    # the paper's variable-length traces, or the ablation (also --trace-span)
    trace_span: Annotated[Literal["variable", "fixed"], tyro.conf.arg(aliases=("--trace-span",))] = "variable"
    trace_thickness: int | None = None  # trace line width in pixels (None: data.traces.default_thickness, 3 at 128)
    # a chunk's actions past its demo's end: "repeat" (the last delta again) or "hold" (stay still, gripper kept)
    action_pad: Literal["repeat", "hold"] = "repeat"
    # the robot's own state at the current frame as a policy input, LIBERO's low-dimensional observation keys
    # (sva_jax.data.windows.PROPRIO_KEYS), e.g. --data.proprio ee_pos gripper_states; (): images only (the paper)
    proprio: tuple[Literal["ee_pos", "ee_ori", "gripper_states", "joint_states"], ...] = ()
    num_workers: int = 4  # loader workers
    # the workers are processes (no interpreter lock shared with the loop that launches the steps), not threads
    worker_processes: bool = False
    prefetch: int = 4  # batches prepared ahead

    def resolved_dir(self) -> str:
        after = f"-after{self.after_success}" if self.after_success else ""
        return self.data_dir or f"data/{self.suite}-{self.image_size}px-{self.demos}demos{after}"


@dataclasses.dataclass(frozen=True)
class StageConfig:
    """Length and batch of one training stage; 0 steps skips the stage."""

    steps: int = 1000
    batch_size: int = 32
    lr: float = 1e-4  # peak learning rate
    warmup_steps: int = 100


@dataclasses.dataclass(frozen=True)
class OptimConfig:
    """AdamW + linear warmup + cosine decay, gradient clipping, EMA (UVA's defaults)."""

    b1: float = 0.9
    b2: float = 0.95
    weight_decay: float = 0.02  # not applied to biases, norms and other 1-D parameters
    min_lr_ratio: float = 0.0  # cosine floor, as a fraction of the peak
    grad_clip: float = 1.0  # global-norm clipping; 0 disables
    ema_power: float = 0.75  # EMA decay = min(ema_max, 1 - (1 + step) ** -ema_power)
    ema_max: float = 0.9999


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    preset: PresetName = "demo"  # the preset whose values are the defaults of every other flag
    run_dir: str | None = None  # None: runs/{preset}-{run_name}, e.g. runs/demo-sva-channel
    stage: Literal["all", "vae", "pretrain", "finetune"] = "all"  # "all" chains vae -> pretrain -> finetune
    model: str = "sva"  # a model family of sva_jax.models.families (sva, uva, dp, dp_tr)
    trace_mode: Literal["channel", "sequence", "none"] | None = None  # SVA's trace input (None: channel); sva only
    resume: bool = False  # continue the run in run_dir exactly where it stopped
    overwrite: bool = False  # delete run_dir first (required to reuse a folder without --resume)
    seed: int = 0
    bf16: bool = False  # SVA / UVA: bfloat16 compute, float32 master weights; DP / DP-Tr stay float32
    fsdp: bool = False  # shard parameters and optimizer state over the data axis (else replicated)
    latent_cache: bool = True  # SVA / UVA after the VAE stage: encode every frame once (data/latents.py), not per step
    log_every: int = 10
    checkpoint_every: int = 500
    sample_every: int = 0  # log decoded sample images every N steps (0: only at the end of a stage)
    # Compile what comes next while a stage's steps run, in background threads: its closing held-out probe (run
    # once on a copy of the starting weights, the result dropped) and, during pretraining, the finetune step
    # (into the persistent cache). auto: on an accelerator, whose host's cores are idle while the device trains
    # (on a CPU the steps would pay for it); never with several devices or processes. Results are unchanged.
    warm_probe: Literal["auto", "on", "off"] = "auto"
    keep_checkpoints: int = 2
    max_steps_per_invocation: int = 0  # checkpoint and exit after this many steps (0: no limit); rerun with --resume
    time_limit_s: float = 0.0  # the same by wall-clock time of this invocation (0: no limit)
    data: DataConfig = DataConfig()
    text: TextConfig = TextConfig()
    vae: VAEConfig = VAEConfig()
    sva: SVAConfig = SVAConfig()
    dp: DPConfig = DPConfig()
    vae_stage: StageConfig = StageConfig(steps=3000, batch_size=64, lr=2e-4, warmup_steps=200)
    pretrain: StageConfig = StageConfig(steps=5000, batch_size=64, lr=1e-4, warmup_steps=500)
    finetune: StageConfig = StageConfig(steps=10000, batch_size=64, lr=1e-4, warmup_steps=500)
    optim: OptimConfig = OptimConfig()

    def __post_init__(self):
        if self.preset not in PRESETS:
            raise ValueError(f"TrainConfig.preset must be one of {PRESETS}, got {self.preset!r}")
        if self.resume and self.overwrite:
            raise ValueError("--resume and --overwrite contradict each other: pick one")
        family = families.get(self.model)
        if self.trace_mode is not None and self.trace_mode not in family.trace_modes:
            takes = f"one of {family.trace_modes}" if family.trace_modes else "none (leave it unset)"
            raise ValueError(f"TrainConfig.trace_mode: --model {self.model} takes {takes}, got {self.trace_mode!r}")
        for name in ("log_every", "checkpoint_every"):
            if getattr(self, name) < 1:
                raise ValueError(f"TrainConfig.{name} must be >= 1, got {getattr(self, name)}")
        if self.sample_every < 0:
            raise ValueError(f"TrainConfig.sample_every must be >= 0, got {self.sample_every}")
        if self.sva.transformer.attention == "cudnn" and not self.bf16:
            raise ValueError("TrainConfig.sva.transformer.attention='cudnn' needs --bf16: cuDNN's fused attention "
                             "takes no float32 (add --sva.transformer.attention xla to train in float32)")

    # -- derived, one place each
    @property
    def family(self) -> families.Family:
        return families.get(self.model)

    @property
    def run_name(self) -> str:
        """The policy's name: the family's run name, with "-fixed" for fixed-span traces."""
        return self.family.run_name(self) + ("-fixed" if self.data.trace_span == "fixed" else "")

    def resolved_run_dir(self) -> str:
        return self.run_dir or f"runs/{self.preset}-{self.run_name}"

    @property
    def stages(self) -> tuple[str, ...]:
        """Stages this run trains, in order (DP baselines train on images directly: finetune only)."""
        family = self.family
        if self.stage != "all" and self.stage not in family.stages:
            raise ValueError(f"--model {self.model} has no {self.stage} stage (its stages: {', '.join(family.stages)})")
        wanted = family.stages if self.stage == "all" else (self.stage,)
        return tuple(s for s in wanted if self.stage_config(s).steps > 0)

    def stage_config(self, stage: str) -> StageConfig:
        return getattr(self, STAGE_FIELDS[stage])

    def with_stage_config(self, stage: str, **changes) -> TrainConfig:
        """This config with ``changes`` to ``stage``'s StageConfig (``batch_size=2``)."""
        return dataclasses.replace(self, **{STAGE_FIELDS[stage]: dataclasses.replace(self.stage_config(stage), **changes)})

    def model_config(self) -> Any:
        """The policy model's config with the data-dependent fields filled in (by the model's family)."""
        return self.family.model_config(self)

    def check(self) -> None:
        """Cross-field consistency that the sub-configs cannot see on their own."""
        if self.data.after_success < 0:
            raise ValueError(f"--data.after-success must be >= 0, got {self.data.after_success}")
        self.family.check(self)
        self.model_config()  # runs the model config's own validation


def preset(name: str, **overrides) -> TrainConfig:
    """A named preset, with top-level fields replaced by ``overrides``."""
    if name not in PRESETS:
        raise ValueError(f"unknown preset {name!r}; choose one of {PRESETS}")
    return dataclasses.replace(_PRESETS[name](), **overrides)


def _tiny() -> TrainConfig:
    return TrainConfig(
        preset="tiny",
        log_every=2,
        checkpoint_every=5,
        data=DataConfig(demos=2, valid=1, image_size=16, max_episode_steps=120, history=2, future=2, stride=2,
                        chunk=8, num_workers=1, prefetch=2),
        text=TextConfig.tiny(),
        vae=VAEConfig.tiny(),
        sva=SVAConfig.tiny(),
        dp=DPConfig.tiny(n_obs_steps=2),
        vae_stage=StageConfig(steps=10, batch_size=4, lr=1e-3, warmup_steps=2),
        pretrain=StageConfig(steps=10, batch_size=4, lr=1e-3, warmup_steps=2),
        finetune=StageConfig(steps=10, batch_size=4, lr=1e-3, warmup_steps=2),
    )


def _demo() -> TrainConfig:
    """Small enough for a 2-core CPU: 32x32 frames (rendering dominates CPU data generation), a VAE /4 to
    the same 8x8 latent grid as ``gpu``, 8 demos per task capped at 120 steps (the expert needs <= ~90)."""
    return TrainConfig(
        preset="demo",
        log_every=10,
        checkpoint_every=100,
        data=DataConfig(demos=8, valid=2, image_size=32, max_episode_steps=120, num_workers=2, prefetch=4),
        text=TextConfig(dim=128),
        vae=VAEConfig(image_size=32, ch=32, ch_mult=(1, 2, 4), num_res_blocks=1, latent_channels=8, norm_groups=16),
        sva=SVAConfig(
            transformer=TransformerConfig(width=128, encoder_depth=2, decoder_depth=2, num_heads=4, dropout=0.0),
            video_head=HeadConfig(width=128, depth=2),
            action_head=ActionHeadConfig(conv_dim=64, pool_size=4, feature_dim=128, head=HeadConfig(width=128, depth=2)),
            diffusion=DiffusionConfig(num_inference_steps=50),
            action_diffusion=DiffusionConfig(num_inference_steps=50, clip_sample=True),
            diffusion_batch_mul=2,
            num_video_iters=4,
        ),
        dp=DPConfig(image_size=32, crop_size=28, resnet_widths=(32, 64, 128), resnet_blocks=(1, 1, 1),
                    down_dims=(64, 128, 256), num_keypoints=16),
        vae_stage=StageConfig(steps=400, batch_size=16, lr=1e-3, warmup_steps=20),
        pretrain=StageConfig(steps=300, batch_size=8, lr=3e-4, warmup_steps=20),
        finetune=StageConfig(steps=500, batch_size=8, lr=3e-4, warmup_steps=20),
    )


def _gpu() -> TrainConfig:
    """One GPU session (experiments/gpu_session.sh): schedules sized so data, the three stages and the
    held-out evaluation fit about 20 minutes of an H100 (BUILD_NOTES.md, "The gpu recipe")."""
    return TrainConfig(
        preset="gpu", bf16=True, log_every=50, checkpoint_every=1000, sample_every=0,
        # loader processes: beside 12 loader threads an H100's SVA finetune step took 127 ms, 67 ms on a batch left on
        # the device (BUILD_NOTES.md, "What the input pipeline costs a training step")
        data=DataConfig(num_workers=12, prefetch=8, worker_processes=True),
        # SVA told the task in words as well as by the trace: 82 / 90 held-out successes against 62 and 63 / 90 of
        # two trainings by the trace alone (BUILD_NOTES.md, "The tenth run"); --sva.no-use-lang for the trace alone
        sva=SVAConfig(use_lang=True),
        # XLA's attention: cuDNN's fused kernel is 9 % faster on the bench's step but its finetune went NaN at
        # step 36 of a recipe run with words (BUILD_NOTES.md, "The ninth run")
        vae_stage=StageConfig(steps=800, batch_size=64, lr=2e-4, warmup_steps=100),
        pretrain=StageConfig(steps=400, batch_size=64, lr=2e-4, warmup_steps=50),
        # 5,000 steps of the 57.6 ms SVA step take the time 4,000 took at 76.8 ms, before the video head ran
        # on the video-mode windows only (BUILD_NOTES.md, "Where the finetune step's time goes")
        finetune=StageConfig(steps=5000, batch_size=64, lr=2e-4, warmup_steps=200),
    )


def _paper() -> TrainConfig:
    return TrainConfig(
        preset="paper",
        bf16=True,
        log_every=100,
        checkpoint_every=5000,
        sample_every=10000,
        # The paper's data: LIBERO-10 with actions, LIBERO-90 as actionless video (45 + 5 held-out demos each).
        data=DataConfig(suite="libero", actionless_tasks=("libero90",), num_workers=16, prefetch=16,
                        worker_processes=True),
        sva=SVAConfig(transformer=TransformerConfig(width=768, encoder_depth=12, decoder_depth=12, num_heads=12)),
        vae_stage=StageConfig(steps=50_000, batch_size=128, lr=2e-4, warmup_steps=1000),
        pretrain=StageConfig(steps=100_000, batch_size=256, lr=1e-4, warmup_steps=1000),
        finetune=StageConfig(steps=100_000, batch_size=256, lr=1e-4, warmup_steps=1000),
    )


_PRESETS = {"tiny": _tiny, "demo": _demo, "gpu": _gpu, "paper": _paper}


# ---------------------------------------------------------------- (de)serialization
def to_json(cfg: Any) -> dict:
    """A dataclass tree -> plain JSON types (tuples become lists)."""
    return json.loads(json.dumps(dataclasses.asdict(cfg)))


def from_json(data: dict, cls: type = TrainConfig, source: str = "config") -> Any:
    """Inverse of :func:`to_json`; unknown or mistyped fields raise naming ``source`` and the field."""
    hints = typing.get_type_hints(cls)
    fields = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - fields)
    if unknown:
        raise ValueError(f"{source}: unknown field(s) {unknown} for {cls.__name__}")
    kwargs = {}
    for name, value in data.items():
        kwargs[name] = _convert(value, hints[name], f"{source}: {cls.__name__}.{name}")
    return cls(**kwargs)


def _convert(value: Any, hint: Any, where: str) -> Any:
    if dataclasses.is_dataclass(hint):
        if not isinstance(value, dict):
            raise ValueError(f"{where}: expected an object, got {type(value).__name__}")
        return from_json(value, hint, where.rsplit(".", 1)[0])
    origin = typing.get_origin(hint)
    if origin is tuple:
        if not isinstance(value, (list, tuple)):
            raise ValueError(f"{where}: expected a list, got {type(value).__name__}")
        return tuple(value)
    if origin in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(hint) if a is not type(None)]
        if value is None:
            return None
        return _convert(value, args[0], where) if len(args) == 1 else value
    return value


def upgrade(data: dict, fmt: str) -> dict:
    """A saved config (:func:`to_json` output) of format ``fmt`` in the current format.

    Format 1 stored a trace mode for every model ("channel" by default, also for dp / dp_tr, which take
    none); format 2 leaves it unset where the model takes no trace mode.
    """
    if fmt == "sva_jax.train_config/1" and isinstance(data, dict):
        family = families.FAMILIES.get(data.get("model", "sva"))
        if family is not None and data.get("trace_mode") not in family.trace_modes:
            data = {**data, "trace_mode": None}
    return data


def canonical(cfg: TrainConfig) -> TrainConfig:
    """``cfg`` with a trace mode equal to its family's default written as unset: the same run either way."""
    modes = cfg.family.trace_modes
    if modes and cfg.trace_mode == modes[0]:
        return dataclasses.replace(cfg, trace_mode=None)
    return cfg


def diff(a: Any, b: Any, prefix: str = "") -> list[str]:
    """Dotted names of the fields where two config trees differ."""
    ja, jb = (to_json(a), to_json(b)) if dataclasses.is_dataclass(a) else (a, b)
    out = []
    for key in sorted(set(ja) | set(jb)):
        va, vb = ja.get(key), jb.get(key)
        if isinstance(va, dict) and isinstance(vb, dict):
            out += diff(va, vb, f"{prefix}{key}.")
        elif va != vb:
            out.append(f"{prefix}{key}")
    return out
