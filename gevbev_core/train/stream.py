"""Fresh synthetic towns streamed to the trainer in memory: StreamSource (a SampleSource)."""

# The stream is a pure function of (StreamConfig, rank, world_size). This rank's towns are the
# global town indices g = j * world_size + rank (j = 0, 1, ...); town g's seed is
# scenario_seed("train", config.seed, g) (a train town: never a validate or test one) and its
# sensor (lidar model, beams) is drawn from the config's mix by that seed. Towns come in
# rounds of `pool`: the frames of a round (frames_per_town of each town, frame_stride 10 Hz
# frames apart) are used in an order permuted per round, each frame as its `cavs` single-CAV
# samples (CAV order permuted per frame), each sample augmented with an RNG seeded by
# (seed, g, frame, CAV). A town is so seen frames_per_town * cavs times, each view once, and
# never again; a round mixes `pool` towns.
#
# Exact resume: the position (samples yielded) is the whole state. A resumed source rebuilds
# the round of its position and skips to it; every RNG is derived from seeds, none is
# carried. Worker processes (spawned: the trainer is never forked) own the towns j with
# j % workers == w, render them ahead of the trainer into bounded queues (prefetch samples
# each) and stop on close(), on an error of either side, and when their parent dies.

from __future__ import annotations

import dataclasses
import json
import multiprocessing as mp
import os
import queue
import signal
import time
import traceback
import weakref
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

import numpy as np

from gevbev_core.data.augment import GeometricConfig
from gevbev_core.data.synth.generate import (
    SynthScenario,
    make_scenario,
    render_frame,
    scenario_seed,
)
from gevbev_core.data.synth.lidar import SENSOR_MODELS, SensorModel
from gevbev_core.data.types import ScenarioFrame
from gevbev_core.errors import ConfigError, GevbevError
from gevbev_core.model.gevbev import ModelConfig
from gevbev_core.train.data import TrainSample, frame_sample

__all__ = ["StreamConfig", "StreamError", "StreamSource"]

#: Retries of a town whose traffic cannot be simulated: index g + k * _RETRY_STRIDE.
_RETRY_STRIDE = 1 << 40
_RETRIES = 4
#: StreamConfig fields that change how, not what, the stream generates.
_EXECUTION = ("workers", "prefetch")
_THREAD_VARS = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")


class StreamError(GevbevError):
    """A stream worker failed or died."""


@dataclass(frozen=True, kw_only=True)
class StreamConfig:
    """What a StreamSource generates.

    seed: the stream seed (town g: scenario_seed("train", seed, g)); pool: towns mixed per
    round; frames_per_town: frames used of each town, frame_stride 10 Hz frames apart;
    cavs: CAVs per frame (each frame gives `cavs` samples); lidar, beams: the sensor mix,
    one drawn per town (uniformly from each tuple; repeat an entry to weight it);
    workers: generating processes (0: generate in the calling process, no prefetch);
    prefetch: samples queued ahead per worker (bounds memory: ~2-3 MB per sample);
    geometric: the geometric augmentation (None: the paper's).
    """

    seed: int = 0
    pool: int = 4
    frames_per_town: int = 8
    frame_stride: int = 3
    cavs: int = 3
    lidar: tuple[SensorModel, ...] = ("carla",)
    beams: tuple[int, ...] = (64,)
    workers: int = 1
    prefetch: int = 8
    geometric: GeometricConfig | None = None

    def __post_init__(self) -> None:
        checks = (
            (self.seed >= 0, f"seed must be >= 0, got {self.seed}"),
            (self.pool >= 1, f"pool must be >= 1, got {self.pool}"),
            (self.frames_per_town >= 1, f"frames_per_town must be >= 1: {self.frames_per_town}"),
            (self.frame_stride >= 1, f"frame_stride must be >= 1, got {self.frame_stride}"),
            (1 <= self.cavs <= 5, f"cavs must be in 1..5, got {self.cavs}"),
            (bool(self.lidar) and set(self.lidar) <= set(SENSOR_MODELS),
             f"lidar must name models of {SENSOR_MODELS}, got {self.lidar}"),
            (bool(self.beams) and set(self.beams) <= {32, 64},
             f"beams must be 32s and 64s, got {self.beams}"),
            (self.workers >= 0, f"workers must be >= 0, got {self.workers}"),
            (self.prefetch >= 1, f"prefetch must be >= 1, got {self.prefetch}"),
        )  # fmt: skip
        for ok, what in checks:
            if not ok:
                raise ConfigError(f"StreamConfig: {what}")

    @property
    def samples_per_round(self) -> int:
        return self.pool * self.frames_per_town * self.cavs


@dataclass(frozen=True)
class _Item:
    """Stream position n: town j of this rank (global index g), frame f of it, CAV slot s."""

    n: int
    j: int
    g: int
    f: int
    s: int


def _round_order(
    config: StreamConfig, rank: int, world_size: int, r: int
) -> list[tuple[int, int]]:
    """(town in round, frame) pairs of round r in their permuted order."""
    pairs = [(p, f) for p in range(config.pool) for f in range(config.frames_per_town)]
    rng = np.random.default_rng(np.random.SeedSequence([config.seed, 0x57EA, rank, world_size, r]))
    return [pairs[i] for i in rng.permutation(len(pairs))]


def _items(
    config: StreamConfig, rank: int, world_size: int, start: int, owner: int | None = None
) -> Iterator[_Item]:
    """The stream's items from position `start` on, forever; with owner: worker owner's only."""
    k = config.cavs
    r = start // config.samples_per_round
    while True:
        for i, (p, f) in enumerate(_round_order(config, rank, world_size, r)):
            base = r * config.samples_per_round + i * k
            j = r * config.pool + p
            if base + k <= start or (owner is not None and j % config.workers != owner):
                continue
            for s in range(max(0, start - base), k):
                yield _Item(base + s, j, j * world_size + rank, f, s)
        r += 1


def towns_seen(config: StreamConfig, rank: int, world_size: int, position: int) -> int:
    """Distinct towns among this rank's first `position` samples."""
    r, rest = divmod(position, config.samples_per_round)
    frames = -(-rest // config.cavs)  # frames of round r begun
    begun = {p for p, _ in _round_order(config, rank, world_size, r)[:frames]} if rest else set()
    return r * config.pool + len(begun)


class _Generator:
    """Renders the stream's samples: towns built once per round, each frame rendered once."""

    def __init__(self, config: StreamConfig, model: ModelConfig) -> None:
        self.config, self.model = config, model
        self.towns: dict[int, SynthScenario] = {}  # by global index, this round's only
        self.round = -1
        self.frame: tuple[tuple[int, int], ScenarioFrame] | None = None

    def town(self, item: _Item) -> SynthScenario:
        c, g = self.config, item.g
        if item.j // c.pool != self.round:  # a new round: its towns replace the last one's
            self.towns.clear()
            self.round = item.j // c.pool
        if g not in self.towns:
            seed = scenario_seed("train", c.seed, g)
            pick = np.random.default_rng(np.random.SeedSequence([seed, 0x5E45]))
            lidar = c.lidar[int(pick.integers(len(c.lidar)))]
            beams = c.beams[int(pick.integers(len(c.beams)))]
            frames = (c.frames_per_town - 1) * c.frame_stride + 1
            for attempt in range(_RETRIES):
                try:
                    self.towns[g] = make_scenario(
                        seed, frames=frames, cavs=c.cavs, beams=beams, lidar=lidar,
                        name=f"stream{c.seed}_{g:07d}",
                    )  # fmt: skip
                    break
                except ConfigError:  # no collision-free traffic in this town: another one
                    if attempt == _RETRIES - 1:
                        raise
                    seed = scenario_seed("train", c.seed, g + (attempt + 1) * _RETRY_STRIDE)
        return self.towns[g]

    def sample(self, item: _Item) -> TrainSample:
        c = self.config
        key = (item.g, item.f)
        if self.frame is None or self.frame[0] != key:
            sc = self.town(item)
            cavs = render_frame(sc, item.f * c.frame_stride)
            self.frame = (key, ScenarioFrame(sc.name, cavs[0].frame_index, cavs[0].stamp_ns, cavs))
        frame = self.frame[1]
        order = np.random.default_rng(np.random.SeedSequence([c.seed, item.g, item.f, 0xCA5]))
        k = int(order.permutation(c.cavs)[item.s])
        rng = np.random.default_rng(np.random.SeedSequence([c.seed, item.g, item.f, k, 0xA116]))
        return frame_sample(
            frame, frame.cavs[k].cav_id, self.model, rng, augment=True, geometric=c.geometric
        )


def _worker(  # noqa: PLR0917
    config: StreamConfig,
    model: ModelConfig,
    rank: int,
    world_size: int,
    owner: int,
    start: int,
    out: Any,
    stop: Any,
    parent: int,
) -> None:
    """Worker `owner`'s loop: its items in order into `out` until stopped or orphaned."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the trainer's to handle

    def put(msg: tuple[Any, ...]) -> bool:
        while not stop.is_set() and os.getppid() == parent:
            try:
                out.put(msg, timeout=0.5)
                return True
            except queue.Full:
                continue
        return False

    gen = _Generator(config, model)
    try:
        for item in _items(config, rank, world_size, start, owner):
            t = time.perf_counter()
            sample = gen.sample(item)
            if not put(("sample", item.n, sample, time.perf_counter() - t)):
                break
    except BaseException:  # reported to the trainer, which raises it
        put(("error", -1, traceback.format_exc(), 0.0))
    out.cancel_join_thread()  # exit without flushing what nobody will read


def _plain(value: Any) -> Any:
    """The JSON form of a state value (tuples and lists alike), for comparisons."""
    return json.loads(json.dumps(value))


def _content(config: dict[str, Any]) -> dict[str, Any]:
    """A StreamConfig's fields that decide what it generates."""
    return {k: v for k, v in config.items() if k not in _EXECUTION}


def _shutdown(procs: list[Any], queues: list[Any], stop: Any) -> None:
    stop.set()
    for q in queues:
        try:
            while True:
                q.get_nowait()
        except (queue.Empty, OSError, ValueError):
            pass
    for p in procs:
        p.join(timeout=10)
        if p.is_alive():
            p.terminate()
            p.join(timeout=5)
    for q in queues:
        q.close()
        q.cancel_join_thread()


class StreamSource:
    """Endless single-CAV training samples of fresh synthetic towns (module comment), this
    rank's shard of them. Implements SampleSource: iterate, state_dict / load_state_dict
    (exact resume), close (stops the workers; also done at exit)."""

    def __init__(
        self,
        model: ModelConfig,
        config: StreamConfig = StreamConfig(),
        *,
        rank: int = 0,
        world_size: int = 1,
    ) -> None:
        if not 0 <= rank < world_size:
            raise ConfigError(
                f"StreamSource: need 0 <= rank < world_size, got {rank}, {world_size}"
            )
        self.model, self.config, self.rank, self.world_size = model, config, rank, world_size
        self.position = 0
        #: seconds the trainer waited for samples / workers spent generating them
        self.wait_s = self.generate_s = 0.0
        self._procs: list[Any] = []
        self._queues: list[Any] = []
        self._stop: Any = None
        self._local: _Generator | None = None
        self._finalizer: weakref.finalize[Any, Any] | None = None

    # --------------------------------------------------------------------- SampleSource

    def __iter__(self) -> Iterator[TrainSample]:
        if self.config.workers == 0:
            return self._iter_local()
        return self._iter_workers()

    def state_dict(self) -> dict[str, Any]:
        return {
            "source": "StreamSource",
            "config": dataclasses.asdict(self.config),
            "rank": self.rank,
            "world_size": self.world_size,
            "position": self.position,
            "towns_seen": self.towns_seen,
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        mine = self.state_dict()
        for key in ("source", "config", "rank", "world_size"):
            want, got = _plain(mine.get(key)), _plain(state.get(key))
            if key == "config" and isinstance(got, dict):  # how many workers is free
                want, got = _content(want), _content(got)
            if got != want:
                raise ConfigError(
                    f"StreamSource.load_state_dict: the state's {key} {got!r} is not this "
                    f"source's {want!r}; resume with the same stream configuration"
                )
        self.close()
        self.position = int(state["position"])

    def close(self) -> None:
        if self._finalizer is not None:
            self._finalizer()  # runs _shutdown once
        self._procs, self._queues, self._stop, self._finalizer = [], [], None, None

    # ------------------------------------------------------------------------ details

    @property
    def towns_seen(self) -> int:
        """Distinct towns among the samples yielded so far (this rank)."""
        return towns_seen(self.config, self.rank, self.world_size, self.position)

    @property
    def worker_seconds(self) -> float:
        """Seconds the worker processes spent generating the samples yielded so far."""
        return self.generate_s if self.config.workers else 0.0

    @property
    def worker_pids(self) -> list[int]:
        return [int(p.pid) for p in self._procs]

    def __enter__(self) -> StreamSource:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _iter_local(self) -> Iterator[TrainSample]:
        gen = self._local = self._local or _Generator(self.config, self.model)
        for item in _items(self.config, self.rank, self.world_size, self.position):
            t = time.perf_counter()
            sample = gen.sample(item)
            self.generate_s += time.perf_counter() - t
            self.position = item.n + 1
            yield sample

    def _start(self) -> None:
        ctx = mp.get_context("spawn")
        self._stop = ctx.Event()
        # One thread per worker (the children read these when they import numpy / torch).
        saved = {k: os.environ.get(k) for k in _THREAD_VARS}
        os.environ.update(dict.fromkeys(_THREAD_VARS, "1"))
        try:
            for w in range(self.config.workers):
                q = ctx.Queue(maxsize=self.config.prefetch)
                args = (self.config, self.model, self.rank, self.world_size, w, self.position,
                        q, self._stop, os.getpid())  # fmt: skip
                p = ctx.Process(target=_worker, args=args, daemon=True, name=f"gevbev-stream-{w}")
                p.start()
                self._procs.append(p)
                self._queues.append(q)
        finally:
            for k, v in saved.items():
                if v is None:
                    os.environ.pop(k, None)
                else:
                    os.environ[k] = v
        self._finalizer = weakref.finalize(self, _shutdown, self._procs, self._queues, self._stop)

    def _get(self, w: int) -> tuple[Any, ...]:
        q, p = self._queues[w], self._procs[w]
        while True:
            try:
                return tuple(q.get(timeout=0.5))
            except queue.Empty:
                if not p.is_alive():
                    try:
                        return tuple(q.get(timeout=0.5))
                    except queue.Empty:
                        raise StreamError(
                            f"stream worker {w} (pid {p.pid}) died with exit code "
                            f"{p.exitcode} at stream position {self.position}"
                        ) from None

    def _iter_workers(self) -> Iterator[TrainSample]:
        if not self._procs:
            self._start()
        try:
            while True:
                n = self.position
                j = next(_items(self.config, self.rank, self.world_size, n)).j
                t = time.perf_counter()
                kind, at, payload, cost = self._get(j % self.config.workers)
                self.wait_s += time.perf_counter() - t
                if kind == "error":
                    raise StreamError(f"stream worker failed at position {n}:\n{payload}")
                if at != n:
                    raise StreamError(f"stream worker sent position {at}, expected {n}")
                self.generate_s += cost
                self.position = n + 1
                yield payload
        except GeneratorExit:  # the consumer let go of this iterator: workers stay ready
            raise
        except BaseException:
            self.close()
            raise
