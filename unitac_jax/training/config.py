"""Training-run configuration: one frozen dataclass tree, named presets, every field overridable.

    python -m unitac_jax.train --config quickstart --stage1.steps=50 --model.variant=vision_only
"""

from __future__ import annotations

import dataclasses

from unitac_jax.config import select_preset


@dataclasses.dataclass(frozen=True)
class DataConfig:
    source: str = "synth"  # "synth": run the jitted expert program; "mcap": read --data.mcap_dir
    mcap_dir: str = ""  # dataset directory (ours or recorded on a real rig in the same layout)
    tasks: tuple[str, ...] = ("insert_usb",)
    episodes_per_task: int = 16  # clean demonstrations per task
    recovery_episodes_per_task: int = 8  # expert under perturbation (disturbance-recovery trajectories)
    perturb_profile: str = "default"
    episode_steps: int = 0  # 0: the task's default episode length
    write_mcap: bool = True  # also write the synthesised episodes to <run>/data as MCAP
    # Failed expert episodes are not demonstrations and are dropped; True keeps them (smoke tests with
    # episodes too short to succeed, or studies of what failure looks like).
    keep_failed_episodes: bool = False
    image_hw: tuple[int, int] = (32, 32)
    tactile_hw: tuple[int, int] = (24, 32)
    # DART exploration noise on the expert's executed arm targets (unitac_jax.data.exploration); the
    # episodes keep the expert's clean actions as labels. 0 = off (the paper's demonstrations).
    exploration_std_rad: float = 0.0
    exploration_tau_steps: float = 10.0
    exploration_steps: int = 0  # noise only in the first N control steps (0: the whole episode)
    # Scripted-expert parameter overrides, "task.field=value" (e.g. insert_usb.max_turn=0.03); the fields
    # are those of the task's expert parameter dataclass (unitac_jax/data/experts/, docs/EXPERTS.md).
    expert_params: tuple[str, ...] = ()
    # Structured exploration: an *executing* expert with these parameter changes on top of expert_params
    # ("task.field=value", e.g. insert_usb.miss_offset=0.0035); the episodes keep the unchanged expert's
    # actions from every state the executed one led to as labels (synth.make_program(executor=...)).
    executor_params: tuple[str, ...] = ()
    # What of an executor's episodes to keep: "demonstrated" (the rows after its last deviation, where the
    # executed and the recorded actions agree, so every action chunk is consistent: synth.demonstrated_suffix)
    # or "all" (the whole episode, its labels the expert's corrections from the deviated states).
    executor_keep: str = "demonstrated"
    # Task (scene) parameter overrides, "task.field=value" (e.g. insert_usb.socket_yaw_range=0): fields of
    # the task's dataclass in unitac_jax/sim/tasks/. They apply to synthesis and to the closed-loop
    # evaluation alike, so a policy is evaluated on the scene distribution it was trained on.
    task_params: tuple[str, ...] = ()


@dataclasses.dataclass(frozen=True)
class OptimConfig:
    lr: float = 2.5e-5  # paper
    weight_decay: float = 0.01  # paper
    warmup_steps: int = 100
    schedule: str = "cosine"  # paper: cosine decay
    grad_clip: float = 1.0
    b1: float = 0.9
    b2: float = 0.95
    ema_decay: float = 0.0  # 0 disables EMA; else the inference params are the EMA


EARLY_EPISODES = ("all", "retried")
EVAL_STAGES = ("final", "stage1", "stage2")


@dataclasses.dataclass(frozen=True)
class StageConfig:
    steps: int = 100
    batch_size: int = 32
    optim: OptimConfig = OptimConfig()
    log_every: int = 10
    checkpoint_every: int = 100
    # Stage 1 and 2 draw the first `early_steps` control steps of every episode `early_weight` times as
    # often as the rest (of the clean draws, in stage 2). The approach, where what only the cameras show
    # decides the action (where the socket is), is a few % of an episode's steps; see
    # training/batches.py. 0 = uniform over steps (the paper).
    early_steps: int = 0
    early_weight: float = 1.0
    # Which episodes' first steps get early_weight: "all", or "retried": only the episodes whose kept part
    # starts after an executor's deviation (data.executor_params with a miss, data.executor_keep=demonstrated),
    # whose first rows are the expert's retry from where the miss left the plug (lift, re-align) rather than
    # the approach from reset.
    early_episodes: str = "all"

    def __post_init__(self):
        if self.early_episodes not in EARLY_EPISODES:
            raise ValueError(f"early_episodes must be one of {list(EARLY_EPISODES)}, got {self.early_episodes!r}")
        if self.early_steps < 0:
            raise ValueError(f"early_steps must be >= 0 (0: uniform over steps), got {self.early_steps}")
        if not self.early_weight >= 0:
            raise ValueError(f"early_weight must be >= 0 (how many times as often the first early_steps steps "
                             f"are drawn), got {self.early_weight}")


@dataclasses.dataclass(frozen=True)
class LossWeights:
    sem: float = 0.1  # paper λ_sem
    coarse: float = 0.1  # paper λ_coarse
    fine: float = 0.1  # paper λ_fine


@dataclasses.dataclass(frozen=True)
class ModelSelect:
    variant: str = "unitac"  # see unitac_jax.models.variants (vision_only, tacvla, vla_touch, tacmamba, ...)
    size: str = "tiny"  # tiny | small | pi05 | paper
    dtype: str = "float32"  # compute dtype: float32 | bfloat16 (params and norms stay fp32)
    # delta: the backbone predicts arm targets relative to the chunk-start joint state (openpi DeltaActions);
    # absolute: the targets themselves (what runs before 2026-12-14 trained). See training/batches.py.
    action_space: str = "delta"  # delta | delta_step (per-position normalisation) | absolute


@dataclasses.dataclass(frozen=True)
class EvalConfig:
    episodes_per_task: int = 16
    conditions: tuple[str, ...] = ("clean", "default")  # perturbation profiles
    seed: int = 1000  # evaluation seeds are disjoint from training seeds
    # Euler steps of the action flow per chunk. A resume may change it, like stage: re-evaluating a finished run
    # with another count writes eval[_<stage>]_flow<n>/ beside its eval/ (stages.eval_marker). Fewer steps is the
    # chunk's latency lever (docs/RUNTIME.md).
    num_flow_steps: int = 10
    trace_episodes: int = 4  # per condition: step-by-step progress traces (eval/trace_<task>.{npz,png}); 0 = off
    # Which checkpoint to evaluate: "final" (stage 2's where the variant has a controller and stage 2 ran,
    # else stage 1's; results in eval/), or "stage1" / "stage2" explicitly (results in eval_<stage>/, e.g.
    # the full model's stage-1 checkpoint, whose untrained controller adds exactly 0: the backbone alone).
    # On a finished run: --stages=eval --eval.stage=stage1 --resume.
    stage: str = "final"

    def __post_init__(self):
        if self.stage not in EVAL_STAGES:
            raise ValueError(f"eval.stage must be one of {list(EVAL_STAGES)}, got {self.stage!r}")
        if self.num_flow_steps < 1:
            raise ValueError(f"eval.num_flow_steps must be >= 1 (Euler steps of the action flow), got {self.num_flow_steps}")


@dataclasses.dataclass(frozen=True)
class MeshConfig:
    fsdp: int = 1  # >1 shards large parameters over that many devices


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    name: str = "quickstart"
    run_dir: str = "runs/quickstart"
    seed: int = 0
    stages: tuple[str, ...] = ("synth", "vmae", "stage1", "stage2", "eval", "export")
    data: DataConfig = DataConfig()
    model: ModelSelect = ModelSelect()
    vmae: StageConfig = StageConfig(steps=100, batch_size=64, optim=OptimConfig(lr=3e-4, warmup_steps=10))
    stage1: StageConfig = StageConfig(steps=200, batch_size=32, optim=OptimConfig(lr=3e-4, warmup_steps=20))
    stage2: StageConfig = StageConfig(steps=100, batch_size=32, optim=OptimConfig(lr=3e-4, warmup_steps=10))
    loss: LossWeights = LossWeights()
    clean_fraction: float = 0.8  # stage 2 mix: 80% clean / 20% disturbance-recovery (paper)
    eval: EvalConfig = EvalConfig()
    mesh: MeshConfig = MeshConfig()
    progress: bool = True


QUICKSTART = TrainConfig()

# One GPU, minutes: two tasks where touch should matter (a sub-millimetre insertion, a force-banded wipe),
# a few hundred demonstrations each, the `small` model. Sized so that a full run and the vision-only
# baseline, side by side on one H100 (experiments/study_touch.py), finish inside ten minutes.
SIM_SMALL = dataclasses.replace(
    QUICKSTART,
    name="sim-small",
    run_dir="runs/sim-small",
    data=DataConfig(
        tasks=("insert_usb", "wipe_board"),
        episodes_per_task=192,
        recovery_episodes_per_task=64,
    ),
    model=ModelSelect(variant="unitac", size="small"),
    vmae=StageConfig(steps=500, batch_size=128, optim=OptimConfig(lr=3e-4, warmup_steps=50)),
    stage1=StageConfig(steps=2000, batch_size=64, optim=OptimConfig(lr=3e-4, warmup_steps=100), log_every=50,
                       checkpoint_every=1000),
    stage2=StageConfig(steps=500, batch_size=64, optim=OptimConfig(lr=3e-4, warmup_steps=50), log_every=50,
                       checkpoint_every=500),
    eval=EvalConfig(episodes_per_task=64),
)

PAPER = dataclasses.replace(
    SIM_SMALL,
    name="paper",
    run_dir="runs/paper",
    data=dataclasses.replace(SIM_SMALL.data, tasks=(
        "adjust_pencil", "adjust_tube", "wipe_board", "wipe_vase",
        "insert_usb", "insert_plug", "assemble_gear_large", "assemble_gear_small",
    ), image_hw=(224, 224), tactile_hw=(240, 320)),
    model=ModelSelect(variant="unitac", size="paper", dtype="bfloat16"),
    vmae=StageConfig(steps=10000, batch_size=256, optim=OptimConfig(lr=1.5e-4, warmup_steps=500)),
    # Paper: AdamW 2.5e-5, wd 0.01, cosine decay, 5k-10k steps (4 x A100).
    stage1=StageConfig(steps=10000, batch_size=32, optim=OptimConfig(), checkpoint_every=1000),
    stage2=StageConfig(steps=5000, batch_size=32, optim=OptimConfig(), checkpoint_every=1000),
    eval=EvalConfig(episodes_per_task=50),
    mesh=MeshConfig(fsdp=1),
)

TRAIN_PRESETS = {"quickstart": QUICKSTART, "sim-small": SIM_SMALL, "paper": PAPER}


def get_preset(name: str) -> TrainConfig:
    return select_preset(TRAIN_PRESETS, name, "training config")
