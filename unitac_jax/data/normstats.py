"""Normalisation statistics per dataset: mean/std and q01/q99 per dimension, streaming and mergeable.

Fields: `proprio` [16], `action` [8] per dimension, `tactile` per channel (normal, shear_x, shear_y) over
both pads and every taxel. Images need none (uint8 → [-1, 1] is fixed). With `action_horizon=H`, also
`action_delta` [8]: the chunk targets a[t+i] − q[t] (i < H, the 7 arm joints relative to the joint state at
the chunk's start, the gripper absolute; `delta_chunks`), what a delta-action policy predicts (openpi's
DeltaActions).

- Mean / std: exact, streaming over episodes with Chan et al.'s pairwise merge of (count, mean, M2) in
  float64, so merging per-batch accumulators equals one pass up to rounding.
- Quantiles: a histogram per dimension on a power-of-two lattice. Bin j covers [(k0+j)·2^e, (k0+j+1)·2^e)
  with `bins` bins (default 2048) and the smallest exponent e whose window holds every value seen; when
  data outgrows the window e grows and each old bin falls wholly into one new bin, so rebinning loses
  nothing. The histogram therefore depends only on the multiset of values, never on the order or the
  batching: merging accumulators gives bit-identical counts to one pass. A quantile follows np.quantile's
  linear rule between the two order statistics around rank q·(n−1); each order statistic is estimated
  inside the bin known to hold it, so the error against np.quantile is below one bin width. The bin
  width 2^e is stored per dimension as `quantile_bin_width` (below 4·(max−min)/bins).

`normalize` / `unnormalize` follow openpi: z-score (x − mean) / (std + eps), or quantile
2 (x − q01) / (q99 − q01 + eps) − 1 (≈ [-1, 1]); both work on numpy and JAX arrays (last axis = dims).
"""

from __future__ import annotations

import dataclasses
import json
import os
from pathlib import Path
from typing import Any, Iterable, Mapping

import numpy as np

from unitac_jax.data import episode as ep_lib
from unitac_jax.data.episode import Episode, EpisodeBatch, EpisodeBuckets
from unitac_jax.data.mcap import TACTILE_TOPICS, Dataset
from unitac_jax.schema import ACTION_DIM, PROPRIO_DIM, TACTILE_CHANNELS

FORMAT = "unitac-normstats/1"
FIELD_DIMS = {"proprio": PROPRIO_DIM, "action": ACTION_DIM, "tactile": len(TACTILE_CHANNELS)}
FIELD_NAMES = {"proprio": ep_lib.PROPRIO_NAMES, "action": ep_lib.ACTION_NAMES, "tactile": TACTILE_CHANNELS}
MODES = ("zscore", "quantile")
_BLOCK = 1 << 18  # rows per histogram update block (bounds float64 temporaries)
_MIN_EXP = -1000  # finest lattice: 2^-e stays a finite double


class NormStatsError(ValueError):
    """Bad statistics input or file; the message names the field and what was expected."""


class RunningStats:
    """Streaming per-dimension count/mean/M2 (Chan merge) + lattice histogram (exact merge) + min/max."""

    def __init__(self, dim: int, bins: int = 2048):
        if bins < 16:
            raise NormStatsError(f"RunningStats: bins={bins}; use at least 16")
        self.dim, self.bins = dim, bins
        self.count = 0
        self.mean = np.zeros(dim)
        self.m2 = np.zeros(dim)
        self.min = np.full(dim, np.inf)
        self.max = np.full(dim, -np.inf)
        self.exp = np.full(dim, _MIN_EXP, np.int64)  # lattice exponent per dim (bin width 2^exp)
        self.k0 = np.zeros(dim, np.int64)  # lattice index of bin 0
        self.counts = np.zeros((dim, bins), np.int64)

    # -- moments -------------------------------------------------------------------------------
    def _merge_moments(self, n: int, mean: np.ndarray, m2: np.ndarray) -> None:
        if n == 0:
            return
        total = self.count + n
        delta = mean - self.mean
        self.mean = self.mean + delta * (n / total)
        self.m2 = self.m2 + m2 + delta**2 * (self.count * n / total)
        self.count = total

    # -- histogram -----------------------------------------------------------------------------
    def _fit_exponent(self, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
        """Smallest e ≥ current whose B-bin window holds [lo, hi] (and whose indices fit int64)."""
        mag = np.maximum(np.abs(lo), np.abs(hi))
        floor_e = np.where(mag > 0, np.floor(np.log2(np.where(mag > 0, mag, 1.0))).astype(np.int64) - 52, _MIN_EXP)
        span = hi - lo
        guess = np.where(
            span > 0, np.floor(np.log2(np.where(span > 0, span, 1.0) / self.bins)).astype(np.int64), _MIN_EXP
        )
        e = np.maximum.reduce([self.exp, floor_e, guess])
        while True:
            width = np.ldexp(1.0, e)
            fits = np.floor(hi / width) - np.floor(lo / width) + 1 <= self.bins
            if fits.all():
                return e
            e = np.where(fits, e, e + 1)

    def _rebin(self, new_exp: np.ndarray, new_k0: np.ndarray) -> None:
        for d in range(self.dim):
            if new_exp[d] == self.exp[d] and new_k0[d] == self.k0[d]:
                continue
            nz = np.nonzero(self.counts[d])[0]
            if nz.size:
                k = (self.k0[d] + nz) >> min(int(new_exp[d] - self.exp[d]), 63)  # floor division by 2^Δe, negatives too
                row = np.zeros(self.bins, np.int64)
                np.add.at(row, k - new_k0[d], self.counts[d, nz])
                self.counts[d] = row
        self.exp, self.k0 = new_exp, new_k0

    def _add_histogram(self, xt: np.ndarray) -> None:
        """xt: [dim, n] float64. Scaling by 2^-e is exact, so a value's bin never depends on batching."""
        idx = np.floor(xt * np.ldexp(1.0, -self.exp)[:, None]).astype(np.int64)
        idx -= self.k0[:, None]
        np.clip(idx, 0, self.bins - 1, out=idx)
        idx += (np.arange(self.dim) * self.bins)[:, None]
        self.counts += np.bincount(idx.ravel(), minlength=self.dim * self.bins).reshape(self.dim, self.bins)

    # -- public --------------------------------------------------------------------------------
    def update(self, x: Any, where: str = "values") -> "RunningStats":
        x = np.asarray(x)
        if x.ndim != 2 or x.shape[1] != self.dim:
            raise NormStatsError(f"{where}: expected values of shape [n, {self.dim}], got {x.shape}")
        for start in range(0, x.shape[0], _BLOCK):
            # [dim, n] contiguous float64: every reduction runs along the fast axis
            xt = np.ascontiguousarray(x[start : start + _BLOCK].T, dtype=np.float64)
            n = xt.shape[1]
            if n == 0:
                continue
            lo, hi = xt.min(axis=1), xt.max(axis=1)
            if not (np.isfinite(lo).all() and np.isfinite(hi).all()):
                raise NormStatsError(f"{where}: non-finite values; statistics need finite data")
            mean = xt.sum(axis=1) / n
            centred = xt - mean[:, None]
            self._merge_moments(n, mean, np.einsum("ij,ij->i", centred, centred))
            self.min, self.max = np.minimum(self.min, lo), np.maximum(self.max, hi)
            new_exp = self._fit_exponent(self.min, self.max)
            self._rebin(new_exp, np.floor(self.min / np.ldexp(1.0, new_exp)).astype(np.int64))
            self._add_histogram(xt)
        return self

    def merge(self, other: "RunningStats") -> "RunningStats":
        """A new accumulator holding both inputs' data (neither input is changed)."""
        if (other.dim, other.bins) != (self.dim, self.bins):
            raise NormStatsError(
                f"cannot merge stats of dim/bins {(other.dim, other.bins)} into {(self.dim, self.bins)}"
            )
        out = RunningStats(self.dim, self.bins)
        for src in (self, other):
            if src.count == 0:
                continue
            out._merge_moments(src.count, src.mean, src.m2)
            out.min, out.max = np.minimum(out.min, src.min), np.maximum(out.max, src.max)
            new_exp = out._fit_exponent(out.min, out.max)
            out._rebin(new_exp, np.floor(out.min / np.ldexp(1.0, new_exp)).astype(np.int64))
            # Bring src's bins onto out's lattice: each src bin falls wholly into one out bin.
            for d in range(self.dim):
                nz = np.nonzero(src.counts[d])[0]
                k = (src.k0[d] + nz) >> min(int(out.exp[d] - src.exp[d]), 63)
                np.add.at(out.counts[d], k - out.k0[d], src.counts[d, nz])
        return out

    def quantile(self, q: float) -> np.ndarray:
        """np.quantile's linear rule on order statistics estimated from the histogram (error < one bin)."""
        if self.count == 0:
            raise NormStatsError("quantile of no data")
        if not 0.0 <= q <= 1.0:
            raise NormStatsError(f"quantile q={q} outside [0, 1]")
        width = np.ldexp(1.0, self.exp)
        h = q * (self.count - 1)
        lo_k = int(np.floor(h))
        hi_k = min(lo_k + 1, self.count - 1)
        out = np.empty(self.dim)
        for d in range(self.dim):
            cdf = np.cumsum(self.counts[d])

            def order_stat(k: int) -> float:
                # the (k+1)-th smallest value lies in the bin where the cumulative count reaches k+1;
                # spread that bin's values evenly across it
                j = int(np.searchsorted(cdf, k + 1, side="left"))
                before = cdf[j - 1] if j > 0 else 0
                return (self.k0[d] + j + (k - before + 0.5) / self.counts[d, j]) * width[d]

            a, b = order_stat(lo_k), order_stat(hi_k)
            out[d] = a + (h - lo_k) * (b - a)
        return np.clip(out, self.min, self.max)

    def finalize(self, names: Iterable[str] | None = None) -> "FieldStats":
        if self.count == 0:
            raise NormStatsError("no data was added; cannot compute statistics")
        return FieldStats(
            count=int(self.count),
            mean=self.mean.copy(),
            std=np.sqrt(self.m2 / self.count),
            q01=self.quantile(0.01),
            q99=self.quantile(0.99),
            min=self.min.copy(),
            max=self.max.copy(),
            quantile_bin_width=np.ldexp(1.0, self.exp),
            names=tuple(names) if names is not None else tuple(str(i) for i in range(self.dim)),
        )


@dataclasses.dataclass(frozen=True)
class FieldStats:
    count: int
    mean: np.ndarray
    std: np.ndarray
    q01: np.ndarray
    q99: np.ndarray
    min: np.ndarray
    max: np.ndarray
    quantile_bin_width: np.ndarray
    names: tuple[str, ...] = ()

    _ARRAYS = ("mean", "std", "q01", "q99", "min", "max", "quantile_bin_width")

    def to_dict(self) -> dict:
        out: dict[str, Any] = {"count": self.count, "names": list(self.names)}
        out.update({k: np.asarray(getattr(self, k), np.float64).tolist() for k in self._ARRAYS})
        return out

    @staticmethod
    def from_dict(data: Mapping[str, Any], where: str = "stats") -> "FieldStats":
        missing = [k for k in ("count",) + FieldStats._ARRAYS if k not in data]
        if missing:
            raise NormStatsError(f"{where}: missing key(s) {missing}")
        arrays = {k: np.asarray(data[k], np.float64) for k in FieldStats._ARRAYS}
        dims = {v.shape for v in arrays.values()}
        if len(dims) != 1 or len(next(iter(dims))) != 1:
            raise NormStatsError(f"{where}: arrays must be 1-D of equal length, got shapes {sorted(dims)}")
        return FieldStats(count=int(data["count"]), names=tuple(data.get("names", ())), **arrays)


@dataclasses.dataclass(frozen=True)
class NormStats:
    fields: Mapping[str, FieldStats]
    num_episodes: int = 0
    num_steps: int = 0
    action_horizon: int = 0  # chunk length of the `action_delta` field (0: no such field)

    def __getitem__(self, name: str) -> FieldStats:
        if name not in self.fields:
            raise NormStatsError(f"no statistics for field {name!r}; have {sorted(self.fields)}")
        return self.fields[name]

    def to_dict(self) -> dict:
        return {
            "format": FORMAT,
            "num_episodes": self.num_episodes,
            "num_steps": self.num_steps,
            "action_horizon": self.action_horizon,
            "quantiles": "lattice histogram, |error vs np.quantile| < quantile_bin_width",
            "fields": {k: v.to_dict() for k, v in self.fields.items()},
        }

    @staticmethod
    def from_dict(data: Mapping[str, Any], where: str = "norm stats") -> "NormStats":
        if data.get("format") != FORMAT:
            raise NormStatsError(f"{where}: format {data.get('format')!r}, expected {FORMAT!r}")
        fields = {k: FieldStats.from_dict(v, f"{where}: field {k!r}") for k, v in data["fields"].items()}
        return NormStats(
            fields=fields,
            num_episodes=int(data.get("num_episodes", 0)),
            num_steps=int(data.get("num_steps", 0)),
            action_horizon=int(data.get("action_horizon", 0)),
        )

    def save(self, path: str | os.PathLike) -> Path:
        path = Path(path)
        tmp = path.with_name(path.name + ".partial")
        tmp.write_text(json.dumps(self.to_dict(), indent=1))
        os.replace(tmp, path)
        return path

    @staticmethod
    def load(path: str | os.PathLike) -> "NormStats":
        path = Path(path)
        try:
            data = json.loads(path.read_text())
        except (OSError, json.JSONDecodeError) as e:
            raise NormStatsError(f"{path}: cannot read norm stats ({e})") from None
        return NormStats.from_dict(data, where=str(path))

    def normalize(self, name: str, x: Any, mode: str = "zscore") -> Any:
        return normalize(x, self[name], mode)

    def unnormalize(self, name: str, x: Any, mode: str = "zscore") -> Any:
        return unnormalize(x, self[name], mode)


ARM_DIMS = 7  # action dims that are joint positions (the delta representation offsets these); the 8th is the gripper


def delta_chunks(proprio: Any, action: Any, horizon: int) -> np.ndarray:
    """[T·H, 8] delta chunk targets of one episode: for every start t and offset i < H, a[min(t+i, T−1)] −
    q[t] on the arm dims (q = proprio[:, :7]), the gripper absolute. The last action is held past the end,
    as training's `sample_batch` does."""
    proprio, action = np.asarray(proprio, np.float64), np.asarray(action, np.float64)
    t_len = action.shape[0]
    idx = np.minimum(np.arange(t_len)[:, None] + np.arange(horizon)[None], t_len - 1)  # [T, H]
    chunk = action[idx].copy()  # [T, H, 8]
    chunk[..., :ARM_DIMS] -= proprio[:, None, :ARM_DIMS]
    return chunk.reshape(-1, action.shape[-1])


def delta_step_names(horizon: int) -> list[str]:
    """Dimension names of `action_delta_step`: each action name at each chunk position, position-major."""
    return [f"{name}[+{i}]" for i in range(horizon) for name in ep_lib.ACTION_NAMES]


class NormStatsAccumulator:
    """Streams episodes (or padded batches) into per-field RunningStats; merge accumulators freely."""

    def __init__(self, bins: int = 2048, action_horizon: int | None = None):
        if action_horizon is not None and action_horizon < 1:
            raise NormStatsError(f"action_horizon must be a positive integer, got {action_horizon}")
        self.bins = bins
        self.action_horizon = action_horizon
        self.stats = {k: RunningStats(d, bins) for k, d in FIELD_DIMS.items()}
        if action_horizon is not None:
            self.stats["action_delta"] = RunningStats(ACTION_DIM, bins)
            # the same chunks with one statistic per chunk position (action space "delta_step")
            self.stats["action_delta_step"] = RunningStats(ACTION_DIM * action_horizon, bins)
        self.num_episodes = 0
        self.num_steps = 0

    def add_episode(self, episode: Episode, skip: Iterable[str] = ()) -> "NormStatsAccumulator":
        """Add one episode's valid steps. Fields in `skip` are left for `add_field_stats` (their statistics
        computed elsewhere, e.g. the tactile ones by the MCAP writer processes); the episode still counts."""
        ep = ep_lib.to_numpy(episode)
        for name in FIELD_DIMS:
            if name in skip:
                continue
            value = getattr(ep, name)
            if value is None:
                raise NormStatsError(f"episode has no {name!r}; read it with every topic (or at least its topic)")
            self.stats[name].update(np.asarray(value).reshape(-1, FIELD_DIMS[name]), where=name)
        if self.action_horizon is not None:
            chunks = delta_chunks(ep.proprio, ep.action, self.action_horizon)
            self.stats["action_delta"].update(chunks, where="action_delta")
            self.stats["action_delta_step"].update(
                chunks.reshape(-1, ACTION_DIM * self.action_horizon), where="action_delta_step"
            )
        self.num_episodes += 1
        self.num_steps += ep_lib.num_steps(ep)
        return self

    def add_batch(self, batch: EpisodeBatch, skip: Iterable[str] = ()) -> "NormStatsAccumulator":
        for episode in ep_lib.unstack_episodes(batch):  # only valid steps count
            self.add_episode(episode, skip)
        return self

    def add_field_stats(self, name: str, stats: "RunningStats") -> "NormStatsAccumulator":
        """Merge statistics of one field computed elsewhere (see `field_running_stats`); exact for the
        histogram, to float64 rounding for the moments."""
        if name not in self.stats:
            raise NormStatsError(f"no field {name!r}; fields are {sorted(self.stats)}")
        if stats.dim != self.stats[name].dim or stats.bins != self.bins:
            raise NormStatsError(
                f"{name}: statistics of dim {stats.dim} with {stats.bins} bins, expected dim "
                f"{self.stats[name].dim} with {self.bins}"
            )
        self.stats[name] = self.stats[name].merge(stats)
        return self

    def merge(self, other: "NormStatsAccumulator") -> "NormStatsAccumulator":
        if other.action_horizon != self.action_horizon:
            raise NormStatsError(
                f"cannot merge accumulators of action_horizon {other.action_horizon} and {self.action_horizon}"
            )
        out = NormStatsAccumulator(self.bins, self.action_horizon)
        out.stats = {k: self.stats[k].merge(other.stats[k]) for k in self.stats}
        out.num_episodes = self.num_episodes + other.num_episodes
        out.num_steps = self.num_steps + other.num_steps
        return out

    def finalize(self) -> NormStats:
        return NormStats(
            fields={
                k: s.finalize(
                    FIELD_NAMES.get(
                        k,
                        delta_step_names(self.action_horizon or 0) if k == "action_delta_step" else ep_lib.ACTION_NAMES,
                    )
                )
                for k, s in self.stats.items()
            },
            num_episodes=self.num_episodes,
            num_steps=self.num_steps,
            action_horizon=self.action_horizon or 0,
        )


def field_running_stats(episode: Episode, name: str, bins: int = 2048) -> RunningStats:
    """One field's RunningStats over an episode's steps, as `NormStatsAccumulator.add_episode` computes it:
    for work done in other processes and merged with `add_field_stats`."""
    value = getattr(ep_lib.to_numpy(episode), name)
    if value is None:
        raise NormStatsError(f"episode has no {name!r}")
    return RunningStats(FIELD_DIMS[name], bins).update(np.asarray(value).reshape(-1, FIELD_DIMS[name]), where=name)


def fields_running_stats(episode: Episode, names: Iterable[str], bins: int = 2048) -> dict[str, RunningStats]:
    """{name: `field_running_stats(episode, name)`} for each field in `names`: a `summarise` function for
    `mcap.write_job_with_summary` (bind `names` with functools.partial), so writer processes compute them."""
    return {name: field_running_stats(episode, name, bins) for name in names}


def compute_norm_stats(episodes: Iterable[Any], bins: int = 2048, action_horizon: int | None = None) -> NormStats:
    """Stats over episodes: an iterable of Episode, (Episode, meta) pairs, EpisodeBatch or EpisodeBuckets, or a
    Dataset.

    `action_horizon` H adds the `action_delta` field (chunks of H targets relative to the chunk-start joint
    state). For a Dataset only the topics the statistics need are read.
    """
    acc = NormStatsAccumulator(bins, action_horizon)
    if isinstance(episodes, Dataset):
        episodes = episodes.iter_episodes(topics=["/joint_states", "/action", *TACTILE_TOPICS])
    for item in episodes:
        if isinstance(item, tuple):
            item = item[0]
        if isinstance(item, EpisodeBuckets):
            for batch in item.batches:
                acc.add_batch(batch)
        elif isinstance(item, EpisodeBatch):
            acc.add_batch(item)
        else:
            acc.add_episode(item)
    return acc.finalize()


def _check_mode(mode: str) -> None:
    if mode not in MODES:
        raise NormStatsError(f"normalisation mode {mode!r} unknown; use one of {MODES}")


def normalize(x: Any, stats: FieldStats, mode: str = "zscore", eps: float = 1e-6) -> Any:
    _check_mode(mode)
    if np.shape(x)[-1] != np.shape(stats.mean)[0]:
        raise NormStatsError(
            f"normalize: last axis of x is {np.shape(x)[-1]}, stats have {np.shape(stats.mean)[0]} dims"
        )
    dtype = getattr(x, "dtype", np.float32)
    if mode == "zscore":
        return (x - stats.mean.astype(dtype)) / (stats.std.astype(dtype) + eps)
    return to_unit(x, stats.q01.astype(dtype), stats.q99.astype(dtype), eps)


def unnormalize(x: Any, stats: FieldStats, mode: str = "zscore", eps: float = 1e-6) -> Any:
    _check_mode(mode)
    if np.shape(x)[-1] != np.shape(stats.mean)[0]:
        raise NormStatsError(
            f"unnormalize: last axis of x is {np.shape(x)[-1]}, stats have {np.shape(stats.mean)[0]} dims"
        )
    dtype = getattr(x, "dtype", np.float32)
    if mode == "zscore":
        return x * (stats.std.astype(dtype) + eps) + stats.mean.astype(dtype)
    return from_unit(x, stats.q01.astype(dtype), stats.q99.astype(dtype), eps)


# The quantile maps on bare arrays, the one implementation: `normalize` above and the policy's transforms
# (`unitac_jax.policy.transforms`, which take the quantiles as parameter arrays) both call these.
def to_unit(x: Any, lo: Any, hi: Any, eps: float = 1e-6) -> Any:
    """Quantile normalisation 2 (x − lo) / (hi − lo + eps) − 1 to ≈[-1, 1], lo/hi the q01/q99 arrays."""
    return (x - lo) / (hi - lo + eps) * 2.0 - 1.0


def from_unit(x: Any, lo: Any, hi: Any, eps: float = 1e-6) -> Any:
    """The inverse of `to_unit`."""
    return (x + 1.0) / 2.0 * (hi - lo + eps) + lo
