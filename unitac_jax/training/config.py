"""Training-run configuration: one frozen dataclass tree, named presets, every field overridable.

python -m unitac_jax.train --config quickstart --stage1.steps=50 --model.variant=vision_only
"""

from __future__ import annotations

import dataclasses
import typing
from typing import Annotated, Any, Literal

from unitac_jax import schema
from unitac_jax.config import (
    ConfigError,
    Decay,
    FieldsByName,
    Fraction,
    NonNegativeFloat,
    NonNegativeInt,
    PositiveFloat,
    PositiveInt,
    check_fields,
    parse_number,
    select_preset,
)

# The names of tasks, perturbation profiles, model variants and sizes are the schema's, which the registries
# in sim/ and models/ are keyed by: config sits below both and cannot import them.
TaskName = Literal[schema.TASKS]
ProfileName = Literal[schema.PERTURB_PROFILES]
VariantName = Literal[schema.MODEL_VARIANTS]
SizeName = Literal[schema.MODEL_SIZES]
StageName = Literal["synth", "vmae", "stage1", "dagger", "stage2", "eval", "export"]
# {task: {field: number or tuple of numbers}}, set one entry at a time: --data.task_params.insert_usb.socket_yaw_range=0
TaskFields = Annotated[FieldsByName, TaskName]
ExecutorKeep = Literal["demonstrated", "all"]
EarlyEpisodes = Literal["all", "retried"]
EvalStage = Literal["final", "stage1", "stage2"]
Schedule = Literal["cosine", "constant"]
ComputeDtype = Literal["float32", "bfloat16"]
ActionSpace = Literal["delta", "delta_step", "absolute"]
BetaUnit = Literal["chunk", "episode"]

EARLY_EPISODES = typing.get_args(EarlyEpisodes)
EVAL_STAGES = typing.get_args(EvalStage)
EXECUTOR_KEEP = typing.get_args(ExecutorKeep)

_TASK_FIELD_OPTIONS = ("task_params", "expert_params", "executor_params")


def _legacy_task_fields(key: str, entries: Any) -> dict:
    """A config.json written when these options were "task.field=value" strings (a tuple joined by ':'),
    read as the {task: {field: value}} they meant."""
    out: dict = {}
    for entry in entries:
        head, sep, value = str(entry).partition("=")
        task, dot, field = head.partition(".")
        try:
            if not (sep and dot and field):
                raise ValueError
            numbers = tuple(parse_number(v) for v in value.split(":"))
        except ValueError:
            raise ConfigError(
                f"data.{key}: the saved entry {entry!r} is not task.field=value; set it again as "
                f"--data.{key}.TASK.FIELD=VALUE"
            ) from None
        out.setdefault(task, {})[field] = numbers[0] if len(numbers) == 1 else numbers
    return out


@dataclasses.dataclass(frozen=True)
class DataConfig:
    source: Literal["synth", "mcap"] = "synth"  # "synth": run the jitted expert program; "mcap": read --data.mcap_dir
    mcap_dir: str = ""  # dataset directory (ours or recorded on a real rig in the same layout)
    tasks: tuple[TaskName, ...] = ("insert_usb",)
    episodes_per_task: NonNegativeInt = 16  # clean demonstrations per task
    recovery_episodes_per_task: NonNegativeInt = 8  # expert under perturbation (disturbance-recovery trajectories)
    # The recovery episodes' pushes: a profile in unitac_jax.sim.perturb.PROFILES / HELD_OUT or one of
    # --data.profiles (checked in TrainConfig.validate, once the user profiles are known).
    perturb_profile: str = "default"
    # User-defined perturbation profiles: a JSON file, inline JSON {name: {field: value, "base": name}} or
    # name:field=value;field=value|name2:... (docs/TRAINING.md, "Perturbation profiles").
    profiles: str = ""
    episode_steps: NonNegativeInt = 0  # 0: the task's default episode length
    write_mcap: bool = True  # also write the synthesised episodes to <run>/data as MCAP
    # A content-addressed cache of synthesised episodes shared by runs (pipeline/data_cache.py): a run whose
    # data config, seed and simulator code match an entry's reuses its episodes instead of synthesising.
    # Empty: off. Studies pass runs/data_cache (docs/TRAINING.md).
    cache_dir: str = ""
    # The synthesis seed: -1 uses the run's --seed. A study over training seeds sets it once (e.g.
    # --data.seed=0 --seed=s) so that every seed trains on the same demonstrations (and, with cache_dir, one
    # synthesis of them).
    seed: int = -1
    # Failed expert episodes are not demonstrations and are dropped; True keeps them (smoke tests with
    # episodes too short to succeed, or studies of what failure looks like).
    keep_failed_episodes: bool = False
    image_hw: tuple[PositiveInt, PositiveInt] = (32, 32)
    tactile_hw: tuple[PositiveInt, PositiveInt] = (24, 32)
    # DART exploration noise on the expert's executed arm targets (unitac_jax.data.exploration); the
    # episodes keep the expert's clean actions as labels. 0 = off (the paper's demonstrations).
    exploration_std_rad: NonNegativeFloat = 0.0
    exploration_tau_steps: PositiveFloat = 10.0
    exploration_steps: NonNegativeInt = 0  # noise only in the first N control steps (0: the whole episode)
    # Scripted-expert parameter overrides per task, e.g. --data.expert_params.insert_usb.max_turn=0.03; the
    # fields are those of the task's expert parameter dataclass (unitac_jax/data/experts/, docs/EXPERTS.md).
    expert_params: TaskFields = FieldsByName()
    # Structured exploration: an *executing* expert with these parameter changes on top of expert_params
    # (e.g. --data.executor_params.insert_usb.miss_offset=0.0035); the episodes keep the unchanged expert's
    # actions from every state the executed one led to as labels (synth.make_program(executor=...)).
    executor_params: TaskFields = FieldsByName()
    # What of an executor's episodes to keep: "demonstrated" (the rows after its last deviation, where the
    # executed and the recorded actions agree, so every action chunk is consistent: synth.demonstrated_suffix)
    # or "all" (the whole episode, its labels the expert's corrections from the deviated states).
    executor_keep: ExecutorKeep = "demonstrated"
    # Task (scene) parameter overrides per task (e.g. --data.task_params.insert_usb.socket_yaw_range=0, a tuple
    # field as --data.task_params.insert_usb.socket_xy_range=0.004,0.004): fields of the task's dataclass in
    # unitac_jax/sim/tasks/. They apply to synthesis and to the closed-loop evaluation alike, so a policy is
    # evaluated on the scene distribution it was trained on.
    task_params: TaskFields = FieldsByName()

    def __post_init__(self):
        check_fields(self)

    @staticmethod
    def from_legacy(key: str, value: Any) -> Any:
        if key in _TASK_FIELD_OPTIONS and isinstance(value, (list, tuple)):
            return _legacy_task_fields(key, value)
        return value


@dataclasses.dataclass(frozen=True)
class OptimConfig:
    lr: NonNegativeFloat = 2.5e-5  # paper
    weight_decay: NonNegativeFloat = 0.01  # paper
    warmup_steps: NonNegativeInt = 100
    schedule: Schedule = "cosine"  # paper: cosine decay
    grad_clip: PositiveFloat = 1.0
    b1: Decay = 0.9
    b2: Decay = 0.95
    ema_decay: Decay = 0.0  # 0 disables EMA; else the inference params are the EMA
    # The update runs on one vector of every trained parameter (optax.flatten): a handful of kernels instead of
    # several per parameter leaf, which is what a tree of a few hundred small leaves spends its update on.
    # Same arithmetic; the optimiser state is then flat, so a checkpoint restores only with the same setting.
    flat_update: bool = False

    def __post_init__(self):
        check_fields(self)


@dataclasses.dataclass(frozen=True)
class StageConfig:
    steps: PositiveInt = 100
    batch_size: PositiveInt = 32
    optim: OptimConfig = OptimConfig()
    log_every: PositiveInt = 10
    checkpoint_every: PositiveInt = 100
    # Stage 1 and 2 draw the first `early_steps` control steps of every episode `early_weight` times as
    # often as the rest (of the clean draws, in stage 2). The approach, where what only the cameras show
    # decides the action (where the socket is), is a few % of an episode's steps; see
    # docs/TRAINING.md. 0 = uniform over steps (the paper).
    early_steps: NonNegativeInt = 0
    # how many times as often the first early_steps steps are drawn
    early_weight: NonNegativeFloat = 1.0
    # Which episodes' first steps get early_weight: "all", or "retried": only the episodes whose kept part
    # starts after an executor's deviation (data.executor_params with a miss, data.executor_keep=demonstrated),
    # whose first rows are the expert's retry from where the miss left the plug (lift, re-align) rather than
    # the approach from reset.
    early_episodes: EarlyEpisodes = "all"

    def __post_init__(self):
        check_fields(self)


@dataclasses.dataclass(frozen=True)
class LossWeights:
    sem: NonNegativeFloat = 0.1  # paper λ_sem
    coarse: NonNegativeFloat = 0.1  # paper λ_coarse
    fine: NonNegativeFloat = 0.1  # paper λ_fine

    def __post_init__(self):
        check_fields(self)


@dataclasses.dataclass(frozen=True)
class ModelSelect:
    variant: VariantName = "unitac"  # see unitac_jax.models.variants (vision_only, tacvla, vla_touch, tacmamba, ...)
    size: SizeName = "tiny"  # tiny | small | pi05 | paper
    dtype: ComputeDtype = "float32"  # compute dtype (params and norms stay fp32)
    # delta: the backbone predicts arm targets relative to the chunk-start joint state (openpi DeltaActions);
    # delta_step: the same, normalised per chunk position; absolute: the targets themselves (what older runs
    # trained). See policy/transforms.py.
    action_space: ActionSpace = "delta"
    # Control steps executed from each chunk before the next plan (closed-loop evaluation, export, runtime):
    # 15 replans at 2 Hz; fewer replans more often, so the backbone sees a push sooner, at that many more chunk
    # inferences per second. 1 .. the action horizon.
    execute_steps: PositiveInt = schema.STEPS_PER_CHUNK
    # Real-time chunking (Black et al. 2025) in the closed-loop evaluation: each plan's flow is guided to agree
    # with the previous chunk's unexecuted rows, and its first rtc_frozen_steps rows (the steps in flight while
    # it computes) are the previous chunk's. Off: every chunk is planned from noise alone, as trained.
    realtime_chunking: bool = False
    rtc_frozen_steps: NonNegativeInt = schema.CHUNK_SLACK_STEPS
    # K, the future tactile steps the queries, the predictors and the controller cover (the paper's horizon
    # sweep); 0 keeps the size's own K (models.variants.MODEL_PRESETS).
    tactile_horizon: NonNegativeInt = 0

    def __post_init__(self):
        check_fields(self)


@dataclasses.dataclass(frozen=True)
class EvalConfig:
    episodes_per_task: PositiveInt = 16
    # Perturbation profiles, each optionally with evaluation-time physics randomisation:
    # "<profile>[+friction][+mass][+fixture]" or "<profile>+physics" (all three); see docs/TRAINING.md.
    conditions: tuple[str, ...] = ("clean", "default")
    # Evaluation-only user profiles, in the forms --data.profiles takes (merged with those).
    profiles: str = ""
    seed: int = 1000  # evaluation seeds are disjoint from training seeds
    # Euler steps of the action flow per chunk. A resume may change it, like stage: re-evaluating a finished run
    # with another count writes eval[_<stage>]_flow<n>/ beside its eval/ (pipeline.evaluate.eval_marker). Fewer steps is the
    # chunk's latency lever (docs/RUNTIME.md).
    num_flow_steps: PositiveInt = 10
    # per condition: step-by-step progress traces (eval/trace_<task>.{npz,png}); 0 = off
    trace_episodes: NonNegativeInt = 4
    # per condition: rollout videos (eval/videos/*.gif: both cameras beside both pads' fields, the push drawn)
    video_episodes: NonNegativeInt = 0
    # Which checkpoint to evaluate: "final" (stage 2's where the variant has a controller and stage 2 ran,
    # else stage 1's; results in eval/), or "stage1" / "stage2" explicitly (results in eval_<stage>/, e.g.
    # the full model's stage-1 checkpoint, whose untrained controller adds exactly 0: the backbone alone).
    # On a finished run: --stages=eval --eval.stage=stage1 --resume.
    stage: EvalStage = "final"
    # UniTacVLA† (the paper's "no touch at inference"): evaluate the trained checkpoint with every tactile input
    # cut (models.unitac: tactile tokens masked out of the prefix, the controller's real-time latents, the
    # bridge's force and the SSM history zeroed). Results in eval[_<stage>]_notouch/, beside the run's eval/.
    drop_tactile: bool = False
    # Score every plan's generated T-CoT against the sim's contact labels at its step (variants with a T-CoT head;
    # each row's "tcot_score", a table in eval.md). Off by default: the plan then runs the greedy decoder, which
    # the actions alone do not need (XLA drops it). `python -m unitac_jax.study` turns it on.
    score_tcot: bool = False

    def __post_init__(self):
        check_fields(self)


@dataclasses.dataclass(frozen=True)
class DaggerConfig:
    """On-policy data (the `dagger` stage, pipeline/dagger.py): per round, the current student drives the scene,
    the expert relabels the states it reached, the new episodes join the dataset and the backbone is fine-tuned
    on all of it with the stage-1 objective."""

    rounds: PositiveInt = 2
    episodes: PositiveInt = 16  # student rollouts per task per round, in the synth stage's clean / pushed mix
    # beta: the probability that the expert rather than the student controls, beta0 * beta_decay**round, drawn
    # per chunk (each 2 Hz chunk executed by one of the two) or per episode (one of them for the whole episode)
    beta0: Fraction = 0.5
    beta_decay: Fraction = 0.5
    beta_unit: BetaUnit = "chunk"
    # control steps of expert rollout recorded from every relabelled (plan-boundary) state; 0 = the model's
    # action horizon, so every state the student planned from gets a whole chunk of expert actions
    label_steps: NonNegativeInt = 0
    steps: PositiveInt = 100  # fine-tune steps per round (stage-1 objective, stage-1 batch size and optimiser)
    log_every: PositiveInt = 10
    checkpoint_every: PositiveInt = 100

    def __post_init__(self):
        check_fields(self)


@dataclasses.dataclass(frozen=True)
class MeshConfig:
    fsdp: PositiveInt = 1  # >1 shards large parameters over that many devices

    def __post_init__(self):
        check_fields(self)


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    name: str = "quickstart"
    run_dir: str = "runs/quickstart"
    seed: int = 0
    # the default run leaves out "dagger" (on-policy rounds after stage 1): --stages=synth,vmae,stage1,dagger,...
    stages: tuple[StageName, ...] = ("synth", "vmae", "stage1", "stage2", "eval", "export")
    data: DataConfig = DataConfig()
    model: ModelSelect = ModelSelect()
    vmae: StageConfig = StageConfig(steps=100, batch_size=64, optim=OptimConfig(lr=3e-4, warmup_steps=10))
    stage1: StageConfig = StageConfig(steps=200, batch_size=32, optim=OptimConfig(lr=3e-4, warmup_steps=20))
    stage2: StageConfig = StageConfig(steps=100, batch_size=32, optim=OptimConfig(lr=3e-4, warmup_steps=10))
    loss: LossWeights = LossWeights()
    dagger: DaggerConfig = DaggerConfig()
    clean_fraction: Fraction = 0.8  # stage 2 mix: 80% clean / 20% disturbance-recovery (paper)
    eval: EvalConfig = EvalConfig()
    mesh: MeshConfig = MeshConfig()
    progress: bool = True
    # JAX's persistent compilation cache (unitac_jax._xla.configure_compile_cache): a directory, "off", or
    # "auto" ($UNITAC_JAX_COMPILE_CACHE, else ~/.cache/unitac_jax/xla on a GPU, off on CPU).
    compile_cache_dir: str = "auto"

    def __post_init__(self):
        check_fields(self)

    def validate(self) -> None:
        """What spans several fields (apply_overrides calls it once every override is in): the per-task
        options name only tasks the run has; the perturbation profiles and evaluation conditions exist and
        every task of the run has their onset phases."""
        check_profiles(self)
        for key in _TASK_FIELD_OPTIONS:
            for task, fields in getattr(self.data, key).items():
                if task not in self.data.tasks:
                    field = next(iter(fields), "FIELD")
                    raise ConfigError(
                        f"--data.{key}.{task}.{field}: task {task!r} is not in --data.tasks "
                        f"{list(self.data.tasks)}; add it there or drop the option"
                    )


def check_profiles(cfg: TrainConfig) -> None:
    """Refuse, before anything compiles, a malformed `--data.profiles` / `--eval.profiles`, a
    `--data.perturb_profile` or `--eval.conditions` entry naming no profile (with a close-match suggestion)
    or an unknown physics randomisation, and a profile whose onset phase a task of the run lacks."""
    from unitac_jax.sim import perturb
    from unitac_jax.sim.tasks import REGISTRY

    data_user = perturb.merge_profiles(cfg.data.profiles)
    user = perturb.merge_profiles(cfg.data.profiles, cfg.eval.profiles)

    def resolve(option: str, name: str, known: dict):
        try:
            prof = perturb.get_profile(name, known)
        except ConfigError as e:
            raise ConfigError(f"{option}: {e}") from None
        for task in cfg.data.tasks:
            phases = REGISTRY[task].phases if task in REGISTRY else ()
            if phases and prof.onset_phase not in phases:
                raise ConfigError(
                    f"{option}: profile {name!r} starts at phase {prof.onset_phase!r}, which task {task!r} does not "
                    f"have (its phases: {list(phases)}); pick another profile or drop the task"
                )

    resolve(f"--data.perturb_profile={cfg.data.perturb_profile}", cfg.data.perturb_profile, data_user)
    for condition in cfg.eval.conditions:
        option = f"--eval.conditions={','.join(cfg.eval.conditions)}"
        try:
            name, _ = perturb.split_condition(condition)
        except ConfigError as e:
            raise ConfigError(f"{option}: {e}") from None
        resolve(option, name, user)


# The smoke run of every stage at the smallest size (insert_usb, which this size does not learn); tests start
# from it.
QUICKSTART = TrainConfig()

# The README's first command: every stage on a 2-core CPU, on the task learned policies came closest on
# (wipe_board: a board placed within ±15 mm and a wide force band, where an insertion needs sub-millimetre
# placement that 32 px cameras do not give). Episodes are 180 steps: the expert finishes well inside them, and on
# CPU every step past that costs synthesis and evaluation time. Replanning every 5 steps lets the backbone correct
# the press and the sweep three times as often as at 15, at little evaluation cost for the tiny model.
# docs/TRAINING.md ("The first policy") lists these fields; tests/training/test_first_policy_preset.py holds the
# two together.
FIRST_POLICY = dataclasses.replace(
    TrainConfig(),
    name="first-policy",
    run_dir="runs/first-policy",
    data=DataConfig(
        tasks=("wipe_board",),
        episodes_per_task=64,
        recovery_episodes_per_task=16,
        episode_steps=180,
    ),
    model=ModelSelect(execute_steps=5),
    stage1=StageConfig(steps=1500, batch_size=32, optim=OptimConfig(lr=1e-3, warmup_steps=20)),
    eval=EvalConfig(episodes_per_task=32),
)

# One GPU, minutes: two tasks where touch should matter (a sub-millimetre insertion, a force-banded wipe),
# a few hundred demonstrations each, the `small` model. Sized so that a full run and the vision-only
# baseline, side by side on one GPU, finish in minutes (docs/TRAINING.md).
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
    stage1=StageConfig(
        steps=2000, batch_size=64, optim=OptimConfig(lr=3e-4, warmup_steps=100), log_every=50, checkpoint_every=1000
    ),
    stage2=StageConfig(
        steps=500, batch_size=64, optim=OptimConfig(lr=3e-4, warmup_steps=50), log_every=50, checkpoint_every=500
    ),
    eval=EvalConfig(episodes_per_task=64),
)

PAPER = dataclasses.replace(
    SIM_SMALL,
    name="paper",
    run_dir="runs/paper",
    data=dataclasses.replace(
        SIM_SMALL.data,
        tasks=(
            "adjust_pencil",
            "adjust_tube",
            "wipe_board",
            "wipe_vase",
            "insert_usb",
            "insert_plug",
            "assemble_gear_large",
            "assemble_gear_small",
        ),
        image_hw=(224, 224),
        tactile_hw=(240, 320),
    ),
    model=ModelSelect(variant="unitac", size="paper", dtype="bfloat16"),
    vmae=StageConfig(steps=10000, batch_size=256, optim=OptimConfig(lr=1.5e-4, warmup_steps=500)),
    # Paper: AdamW 2.5e-5, wd 0.01, cosine decay, 5k-10k steps (4 x A100).
    stage1=StageConfig(steps=10000, batch_size=32, optim=OptimConfig(), checkpoint_every=1000),
    stage2=StageConfig(steps=5000, batch_size=32, optim=OptimConfig(), checkpoint_every=1000),
    eval=EvalConfig(episodes_per_task=50),
    mesh=MeshConfig(fsdp=1),
)

TRAIN_PRESETS = {"quickstart": QUICKSTART, "first-policy": FIRST_POLICY, "sim-small": SIM_SMALL, "paper": PAPER}


def get_preset(name: str) -> TrainConfig:
    return select_preset(TRAIN_PRESETS, name, "training config")
