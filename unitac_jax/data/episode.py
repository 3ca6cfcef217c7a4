"""The episode layout: per-step arrays of one demonstration (or a padded batch of them) and its metadata.

An `Episode` is a frozen dataclass registered as a JAX pytree, so the synthesis program can return one
straight from a jitted function (leaves are device arrays) and training can consume it without a host
round trip. Every leaf has a leading time axis T (30 Hz control steps, `schema.CONTROL_HZ`):

==================  =================  =======  ==========================================================
field               shape              dtype    meaning
==================  =================  =======  ==========================================================
images              [T, 2, Hi, Wi, 3]  uint8    RGB, cameras in `schema.CAMERAS` order (wrist, first_person)
tactile             [T, 2, Ht, Wt, 3]  float32  gel fields, pads in `schema.PADS` order, channels normal,
                                                shear_x, shear_y (`schema.TACTILE_CHANNELS`)
proprio             [T, 16]            float32  q_arm(7) rad, q_grip(1) m, qd_arm(7) rad/s, qd_grip(1) m/s
action              [T, 8]             float32  joint-position targets: 7 arm (rad) + gripper opening (m)
labels.stage        [T]                int8     index into `schema.STAGES`
labels.intensity    [T]                float32  contact intensity in [0, 1]
labels.intensity_level [T]             int8     index into `schema.INTENSITIES`
labels.slip_risk    [T]                int8     index into `schema.SLIP_RISKS`
labels.slip_score   [T]                float32  continuous slip measure behind `slip_risk`
labels.visible      [T, 2]             bool     contact region visible from each camera (CAMERAS order)
labels.dominant     [T]                int8     index into `schema.DOMINANT_MODALITIES`
pad_wrench          [T, 2, 3]          float32  per pad (fx, fy, fn) in the pad frame, N
perturbation        [T, 2, 6]          float32  external wrench on (held object, hand): force xyz (N) +
                                                torque xyz (N·m), world frame
perturbed           [T]                bool     a perturbation wrench is applied at this step
recovery            [T]                bool     the expert is recovering from a perturbation
time_ns             [T]                int64    sim (or robot) time of the step, ns, strictly increasing
==================  =================  =======  ==========================================================

`time_ns` is int64: with JAX's default 32-bit mode it cannot live on device (2^31 ns is 2 s), so the
synthesis program returns step indices and the host fills it with `control_times_ns`.

A batch is an `EpisodeBatch`: the same fields with a leading [N] axis plus `length` [N]; episodes shorter
than T are padded at the end (padding content is unspecified and never read).

Fields may be None in an episode read back from a subset of topics (`validate(..., partial=True)`).
"""

from __future__ import annotations

import dataclasses
import json
from typing import Any, Iterator, Mapping, Sequence

import jax
import numpy as np

from unitac_jax.schema import (
    ACTION_DIM,
    CAMERAS,
    CONTROL_HZ,
    DOMINANT_MODALITIES,
    INTENSITIES,
    PADS,
    PROPRIO_DIM,
    SLIP_RISKS,
    STAGES,
    TACTILE_CHANNELS,
    ObsSpec,
    SchemaError,
)

PERTURBATION_TARGETS = ("object", "hand")  # rows of `perturbation`: held object, hand
WRENCH_DIM = 6  # force xyz + torque xyz
PAD_WRENCH_COMPONENTS = ("fx", "fy", "fn")
PROPRIO_NAMES = (
    tuple(f"q_arm{i + 1}" for i in range(7)) + ("q_grip",) + tuple(f"qd_arm{i + 1}" for i in range(7)) + ("qd_grip",)
)
ACTION_NAMES = tuple(f"joint{i + 1}" for i in range(7)) + ("gripper",)


class EpisodeError(SchemaError):
    """An episode does not match the layout; the message names the field, what was expected and what came."""


@dataclasses.dataclass(frozen=True)
class Labels:
    stage: Any
    intensity: Any
    intensity_level: Any
    slip_risk: Any
    slip_score: Any
    visible: Any
    dominant: Any


@dataclasses.dataclass(frozen=True)
class Episode:
    images: Any
    tactile: Any
    proprio: Any
    action: Any
    labels: Labels | None
    pad_wrench: Any
    perturbation: Any
    perturbed: Any
    recovery: Any
    time_ns: Any


@dataclasses.dataclass(frozen=True)
class EpisodeBatch:
    episodes: Episode  # every leaf has a leading [N] axis
    length: Any  # [N] int: valid steps of each episode; steps >= length are padding


@dataclasses.dataclass(frozen=True)
class EpisodeBuckets:
    """Episodes of several padded batches, in order, each batch padded only to its own longest episode.

    A dataset that mixes long demonstrations with short relabelled segments (DAgger's) is held this way:
    padding every segment to the longest demonstration would multiply its memory by their length ratio.
    """

    batches: tuple[EpisodeBatch, ...]

    @property
    def length(self) -> np.ndarray:  # [N] int, the episodes of every batch in order
        return np.concatenate([np.asarray(b.length) for b in self.batches]).astype(np.int32)


def as_batches(data: "EpisodeBatch | EpisodeBuckets") -> tuple[EpisodeBatch, ...]:
    """The padded batches that hold `data`'s episodes, in order."""
    return data.batches if isinstance(data, EpisodeBuckets) else (data,)


def valid_steps(batch: EpisodeBatch) -> Episode:
    """Every valid step of `batch`, episode-major, as numpy leaves [sum(length), ...] (padding dropped)."""
    host = to_numpy(batch.episodes)
    lengths = np.asarray(batch.length)
    t = jax.tree.leaves(host)[0].shape[1]
    keep = np.arange(t)[None] < lengths[:, None]
    return jax.tree.map(lambda a: a[keep], host)


LABEL_FIELDS = tuple(f.name for f in dataclasses.fields(Labels))
EPISODE_FIELDS = tuple(f.name for f in dataclasses.fields(Episode))

jax.tree_util.register_dataclass(Labels, data_fields=list(LABEL_FIELDS), meta_fields=[])
jax.tree_util.register_dataclass(Episode, data_fields=list(EPISODE_FIELDS), meta_fields=[])
jax.tree_util.register_dataclass(EpisodeBatch, data_fields=["episodes", "length"], meta_fields=[])

# Categorical label fields and the vocabulary each indexes.
CATEGORICAL_LABELS = {
    "stage": STAGES,
    "intensity_level": INTENSITIES,
    "slip_risk": SLIP_RISKS,
    "dominant": DOMINANT_MODALITIES,
}


def field_specs(spec: ObsSpec = ObsSpec()) -> dict[str, tuple[tuple[int, ...], np.dtype]]:
    """Per-step shape and dtype of every leaf, keyed by dotted path ("labels.stage")."""
    h, w = spec.image_hw
    th, tw = spec.tactile_hw
    return {
        "images": ((len(CAMERAS), h, w, 3), np.dtype(np.uint8)),
        "tactile": ((len(PADS), th, tw, len(TACTILE_CHANNELS)), np.dtype(np.float32)),
        "proprio": ((PROPRIO_DIM,), np.dtype(np.float32)),
        "action": ((ACTION_DIM,), np.dtype(np.float32)),
        "labels.stage": ((), np.dtype(np.int8)),
        "labels.intensity": ((), np.dtype(np.float32)),
        "labels.intensity_level": ((), np.dtype(np.int8)),
        "labels.slip_risk": ((), np.dtype(np.int8)),
        "labels.slip_score": ((), np.dtype(np.float32)),
        "labels.visible": ((len(CAMERAS),), np.dtype(np.bool_)),
        "labels.dominant": ((), np.dtype(np.int8)),
        "pad_wrench": ((len(PADS), len(PAD_WRENCH_COMPONENTS)), np.dtype(np.float32)),
        "perturbation": ((len(PERTURBATION_TARGETS), WRENCH_DIM), np.dtype(np.float32)),
        "perturbed": ((), np.dtype(np.bool_)),
        "recovery": ((), np.dtype(np.bool_)),
        "time_ns": ((), np.dtype(np.int64)),
    }


def get_field(ep: Episode, path: str) -> Any:
    head, _, rest = path.partition(".")
    value = getattr(ep, head)
    if rest:
        return None if value is None else getattr(value, rest)
    return value


def iter_fields(ep: Episode) -> Iterator[tuple[str, Any]]:
    for path in field_specs():
        yield path, get_field(ep, path)


def from_flat(fields: Mapping[str, Any]) -> Episode:
    """Build an Episode from {dotted path: array}; absent paths become None."""
    unknown = set(fields) - set(field_specs())
    if unknown:
        raise EpisodeError(f"unknown episode field(s) {sorted(unknown)}; known: {sorted(field_specs())}")
    label_values = {name: fields.get("labels." + name) for name in LABEL_FIELDS}
    labels = Labels(**label_values) if any(v is not None for v in label_values.values()) else None
    top = {name: fields.get(name) for name in EPISODE_FIELDS if name != "labels"}
    return Episode(labels=labels, **top)


def to_flat(ep: Episode) -> dict[str, Any]:
    return {path: value for path, value in iter_fields(ep) if value is not None}


def to_numpy(tree: Any) -> Any:
    """Device arrays → host numpy arrays (one transfer per leaf)."""
    return jax.tree.map(np.asarray, tree)


def num_steps(ep: Episode) -> int:
    for _, value in iter_fields(ep):
        if value is not None:
            return int(np.shape(value)[0])
    raise EpisodeError("episode has no fields at all")


def take_steps(ep: Episode, index: Any) -> Episode:
    """Select steps (a slice, an index array or a boolean mask) from every present field."""
    return jax.tree.map(lambda a: a[index], ep)


def control_times_ns(num: int, hz: int = CONTROL_HZ, start_ns: int = 0) -> np.ndarray:
    """Time of each control step in ns, rounded to the nearest ns (30 Hz steps are 33 333 333.3 ns)."""
    steps = np.arange(num, dtype=np.int64)
    return start_ns + (steps * 1_000_000_000 + hz // 2) // hz


def _fail(where: str, path: str, message: str) -> None:
    raise EpisodeError(f"{where}: field {path!r} {message}")


def validate(
    ep: Episode,
    spec: ObsSpec = ObsSpec(),
    *,
    partial: bool = False,
    batch_dims: int = 0,
    where: str = "episode",
) -> int:
    """Check shapes, dtypes and value ranges of every field; return the number of steps T.

    With `partial=True` absent (None) fields are allowed (episodes read from a subset of topics).
    `batch_dims` leading axes are allowed before T (value checks then cover padding as well; use
    `validate_batch` for padded batches). Raises `EpisodeError` naming the field, expected and actual.
    """
    if not isinstance(ep, Episode):
        raise EpisodeError(f"{where}: expected an unitac_jax.data.episode.Episode, got {type(ep).__name__}")
    specs = field_specs(spec)
    steps = None
    lead_shape = None
    for path, (shape, dtype) in specs.items():
        value = get_field(ep, path)
        if value is None:
            if partial:
                continue
            _fail(where, path, "is missing (None); every field is required unless partial=True")
        got_shape = tuple(np.shape(value))
        got_dtype = np.dtype(value.dtype) if hasattr(value, "dtype") else np.asarray(value).dtype
        n_lead = batch_dims + 1
        if len(got_shape) != n_lead + len(shape) or got_shape[n_lead:] != shape:
            expect = ("N",) * batch_dims + ("T",) + shape
            _fail(where, path, f"has shape {got_shape}, expected {expect} (spec {spec})")
        if got_dtype != dtype:
            hint = (
                " (fill time_ns on the host with control_times_ns: int64 does not fit device int32)"
                if path == "time_ns"
                else ""
            )
            _fail(where, path, f"has dtype {got_dtype}, expected {dtype}; cast it before writing{hint}")
        if lead_shape is None:
            lead_shape, steps = got_shape[:n_lead], got_shape[batch_dims]
        elif got_shape[:n_lead] != lead_shape:
            _fail(where, path, f"has leading shape {got_shape[:n_lead]}, but other fields have {lead_shape}")
        _check_values(where, path, np.asarray(value), batch_dims)
    if steps is None:
        raise EpisodeError(f"{where}: every field is None")
    if steps < 1:
        raise EpisodeError(f"{where}: episode has {steps} steps; at least one is needed")
    return int(steps)


def _check_values(where: str, path: str, arr: np.ndarray, batch_dims: int) -> None:
    name = path.partition(".")[2]
    if name in CATEGORICAL_LABELS:
        vocab = CATEGORICAL_LABELS[name]
        bad = (arr < 0) | (arr >= len(vocab))
        if bad.any():
            idx = tuple(int(i) for i in np.argwhere(bad)[0])
            _fail(
                where, path, f"has value {int(arr[idx])} at {idx}; expected an index into {vocab} (0..{len(vocab) - 1})"
            )
    elif arr.dtype.kind == "f":
        bad = ~np.isfinite(arr)
        if bad.any():
            idx = tuple(int(i) for i in np.argwhere(bad)[0])
            _fail(where, path, f"has non-finite value {arr[idx]} at {idx}; every float must be finite")
        if path == "labels.intensity" and ((arr < 0) | (arr > 1)).any():
            idx = tuple(int(i) for i in np.argwhere((arr < 0) | (arr > 1))[0])
            _fail(where, path, f"has value {arr[idx]} at {idx}; expected intensity in [0, 1]")
    elif path == "time_ns" and batch_dims == 0:
        if arr[0] < 0:
            _fail(where, path, f"starts at {arr[0]} ns; times must be >= 0 (MCAP log times are unsigned)")
        steps = np.diff(arr)
        if (steps <= 0).any():
            i = int(np.argmax(steps <= 0))
            _fail(where, path, f"is not strictly increasing: step {i} at {arr[i]} ns, step {i + 1} at {arr[i + 1]} ns")


def validate_batch(batch: EpisodeBatch, spec: ObsSpec = ObsSpec(), *, where: str = "episode batch") -> tuple[int, int]:
    """Check an EpisodeBatch (fields [N, T, ...], `length` [N]); return (N, T). Only valid steps are value-checked."""
    if not isinstance(batch, EpisodeBatch):
        raise EpisodeError(f"{where}: expected an EpisodeBatch, got {type(batch).__name__}")
    lengths = np.asarray(batch.length)
    if lengths.ndim != 1 or lengths.dtype.kind not in "iu":
        raise EpisodeError(f"{where}: length has shape {lengths.shape} dtype {lengths.dtype}, expected [N] integers")
    host = to_numpy(batch.episodes)
    # Shapes/dtypes on the whole padded batch, values per episode on its valid steps.
    first = host.images if host.images is not None else next(v for _, v in iter_fields(host) if v is not None)
    n, t = np.shape(first)[:2]
    if lengths.shape[0] != n:
        raise EpisodeError(f"{where}: length has {lengths.shape[0]} entries, but the fields hold {n} episodes")
    if ((lengths < 1) | (lengths > t)).any():
        i = int(np.argmax((lengths < 1) | (lengths > t)))
        raise EpisodeError(f"{where}: length[{i}] = {lengths[i]}; expected 1..{t} (the padded T)")
    for i in range(n):
        validate(unstack_one(batch, i, host=host), spec, where=f"{where}[{i}]")
    return int(n), int(t)


def unstack_one(batch: EpisodeBatch, i: int, host: Episode | None = None) -> Episode:
    """Episode i of a batch, cut to its valid length, as numpy arrays."""
    host = to_numpy(batch.episodes) if host is None else host
    n = int(np.asarray(batch.length)[i])
    return jax.tree.map(lambda a: a[i, :n], host)


def unstack_episodes(batch: EpisodeBatch) -> list[Episode]:
    host = to_numpy(batch.episodes)
    return [unstack_one(batch, i, host=host) for i in range(int(np.shape(batch.length)[0]))]


def stack_episodes(episodes: Sequence[Episode]) -> EpisodeBatch:
    """Pad episodes to the longest (zeros) and stack them into an EpisodeBatch of numpy arrays."""
    if not episodes:
        raise EpisodeError("stack_episodes: no episodes given")
    host = [to_numpy(e) for e in episodes]
    lengths = np.array([num_steps(e) for e in host], dtype=np.int32)
    t = int(lengths.max())

    def pad_stack(*leaves):
        out = np.zeros((len(leaves), t) + leaves[0].shape[1:], leaves[0].dtype)
        for i, leaf in enumerate(leaves):
            out[i, : leaf.shape[0]] = leaf
        return out

    return EpisodeBatch(episodes=jax.tree.map(pad_stack, *host), length=lengths)


# ---------------------------------------------------------------------------------------------------
# Metadata


FORMAT_VERSION = "unitac-episode/1"


@dataclasses.dataclass(frozen=True)
class EpisodeMeta:
    """What is known about an episode as a whole (stored as the MCAP Metadata record "unitac.episode").

    `success` is the task's success predicate at the end of the episode; `expert_success` is what the
    scripted expert (or the teleoperator of a real recording) reported. `scene_mjcf` travels as an MCAP
    attachment, not in the metadata record. `extra` carries any further string key/values (robot serial,
    operator, source = "sim" | "real", …).
    """

    task: str
    instruction: str
    seed: int
    success: bool
    expert_success: bool
    perturbation_profile: str = "clean"
    obs_spec: ObsSpec = ObsSpec()
    scene_mjcf: str | None = None
    control_hz: int = CONTROL_HZ
    extra: Mapping[str, str] = dataclasses.field(default_factory=dict)

    def to_strings(self, num_steps: int) -> dict[str, str]:
        """The MCAP Metadata map (string → string)."""
        out = {
            "format": FORMAT_VERSION,
            "task": self.task,
            "instruction": self.instruction,
            "seed": str(int(self.seed)),
            "success": _bool_text(self.success),
            "expert_success": _bool_text(self.expert_success),
            "perturbation_profile": self.perturbation_profile,
            "obs_spec": json.dumps(
                {"image_hw": list(self.obs_spec.image_hw), "tactile_hw": list(self.obs_spec.tactile_hw)}
            ),
            "control_hz": str(int(self.control_hz)),
            "num_steps": str(int(num_steps)),
            "cameras": ",".join(CAMERAS),
            "pads": ",".join(PADS),
            "tactile_channels": ",".join(TACTILE_CHANNELS),
        }
        clash = set(self.extra) & set(out)
        if clash:
            raise EpisodeError(f"EpisodeMeta.extra uses reserved key(s) {sorted(clash)}; rename them")
        out.update({str(k): str(v) for k, v in self.extra.items()})
        return out

    @staticmethod
    def from_strings(data: Mapping[str, str], scene_mjcf: str | None = None, where: str = "metadata") -> "EpisodeMeta":
        required = ("task", "instruction", "seed", "success", "expert_success", "obs_spec")
        missing = [k for k in required if k not in data]
        if missing:
            raise EpisodeError(f"{where}: metadata lacks key(s) {missing}; expected {list(required)} at least")
        if data.get("format", FORMAT_VERSION) != FORMAT_VERSION:
            raise EpisodeError(f"{where}: format {data['format']!r}, this reader understands {FORMAT_VERSION!r}")
        try:
            spec_d = json.loads(data["obs_spec"])
            spec = ObsSpec(
                image_hw=tuple(int(v) for v in spec_d["image_hw"]),
                tactile_hw=tuple(int(v) for v in spec_d["tactile_hw"]),
            )
            seed = int(data["seed"])
            control_hz = int(data.get("control_hz", CONTROL_HZ))
        except (ValueError, KeyError, TypeError) as e:
            raise EpisodeError(f"{where}: cannot parse obs_spec/seed/control_hz ({e}); got {dict(data)}") from None
        reserved = set(EpisodeMeta(task="", instruction="", seed=0, success=False, expert_success=False).to_strings(0))
        return EpisodeMeta(
            task=data["task"],
            instruction=data["instruction"],
            seed=seed,
            success=_parse_bool(data["success"], "success", where),
            expert_success=_parse_bool(data["expert_success"], "expert_success", where),
            perturbation_profile=data.get("perturbation_profile", "clean"),
            obs_spec=spec,
            scene_mjcf=scene_mjcf,
            control_hz=control_hz,
            extra={k: v for k, v in data.items() if k not in reserved},
        )


def _bool_text(value: Any) -> str:
    return "true" if bool(value) else "false"


def _parse_bool(text: str, key: str, where: str) -> bool:
    if text in ("true", "false"):
        return text == "true"
    raise EpisodeError(f"{where}: metadata key {key!r} is {text!r}, expected 'true' or 'false'")


def spec_of(ep: Episode) -> ObsSpec:
    """The ObsSpec (resolutions) an episode's arrays have."""
    if ep.images is None or ep.tactile is None:
        raise EpisodeError("spec_of: images and tactile are needed to tell the resolution")
    ih, iw = np.shape(ep.images)[-3:-1]
    th, tw = np.shape(ep.tactile)[-3:-1]
    return ObsSpec(image_hw=(int(ih), int(iw)), tactile_hw=(int(th), int(tw)))


# ---------------------------------------------------------------------------------------------------
# Random episodes: exercise the I/O path and the statistics (tests, benchmarks); they follow the layout
# but carry no physics.


def random_episode(rng: np.random.Generator, num: int, spec: ObsSpec = ObsSpec(), start_ns: int = 0) -> Episode:
    """A valid episode of `num` steps with every field filled with random values (not a demonstration)."""
    f = field_specs(spec)

    def normal(path, scale=1.0):
        return (rng.standard_normal((num,) + f[path][0]) * scale).astype(np.float32)

    def cat(path):
        return rng.integers(0, len(CATEGORICAL_LABELS[path.partition(".")[2]]), num).astype(np.int8)

    labels = Labels(
        stage=cat("labels.stage"),
        intensity=rng.random(num, dtype=np.float32),
        intensity_level=cat("labels.intensity_level"),
        slip_risk=cat("labels.slip_risk"),
        slip_score=rng.random(num, dtype=np.float32),
        visible=rng.random((num, len(CAMERAS))) < 0.5,
        dominant=cat("labels.dominant"),
    )
    return Episode(
        images=rng.integers(0, 256, (num,) + f["images"][0], dtype=np.uint8),
        tactile=normal("tactile", 0.3),
        proprio=normal("proprio"),
        action=normal("action"),
        labels=labels,
        pad_wrench=normal("pad_wrench", 5.0),
        perturbation=normal("perturbation", 2.0),
        perturbed=rng.random(num) < 0.2,
        recovery=rng.random(num) < 0.2,
        time_ns=control_times_ns(num, start_ns=start_ns),
    )
