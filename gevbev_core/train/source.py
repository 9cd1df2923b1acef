"""Where the training loop gets its samples: the SampleSource protocol and its folder and
in-memory sources (StreamSource, gevbev_core/train/stream.py, is the third).

Every source is one rank's shard of an endless, deterministic sequence: its state is its
position (samples yielded), so a resumed source continues exactly, and sample n of rank r is
the same whatever the process count, as long as world_size is (FolderSource and ListSource:
sample n of rank r is global sample n * world_size + r of the single-process order).
"""

from __future__ import annotations

import itertools
import time
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any, Generic, Protocol, TypeVar, runtime_checkable

import numpy as np
from torch.utils.data import DataLoader, Dataset

from gevbev_core.errors import ConfigError
from gevbev_core.model.gevbev import ModelConfig
from gevbev_core.train.data import Item, TrainSample, list_items, load_item

__all__ = ["FolderSource", "ListSource", "SampleSource", "check_state"]

T = TypeVar("T")
T_co = TypeVar("T_co", covariant=True)


@runtime_checkable
class SampleSource(Protocol[T_co]):
    """Rank `rank` of `world_size`'s endless samples. state_dict() / load_state_dict(): the
    exact position; close(): stop any worker. worker_seconds: CPU seconds spent generating
    samples outside this process (0 when it generates in-process)."""

    rank: int
    world_size: int

    def __iter__(self) -> Iterator[T_co]: ...

    def state_dict(self) -> dict[str, Any]: ...

    def load_state_dict(self, state: dict[str, Any]) -> None: ...

    def close(self) -> None: ...

    @property
    def worker_seconds(self) -> float: ...


def check_state(mine: dict[str, Any], state: dict[str, Any], keys: Sequence[str]) -> None:
    """ConfigError unless `state` agrees with this source's own state on `keys`."""
    for key in keys:
        if state.get(key) != mine.get(key):
            raise ConfigError(
                f"{mine.get('source')}.load_state_dict: the state's {key} {state.get(key)!r} "
                f"is not this source's {mine.get(key)!r}; resume with the same data, seed "
                "and process count"
            )


def _global_index(n: int, rank: int, world_size: int, size: int, seed: int) -> tuple[int, int]:
    """(epoch, item) of this rank's sample n: global sample q = n * world_size + rank of
    epochs that each visit the `size` items once, in an order permuted per epoch."""
    epoch, k = divmod(n * world_size + rank, size)
    order = np.random.default_rng(np.random.SeedSequence([seed, 0xE90C, epoch])).permutation(size)
    return epoch, int(order[k])


class _Positions(Dataset[tuple[TrainSample, float]]):
    """Sample n of a FolderSource (for a DataLoader's workers) and the CPU seconds it took."""

    def __init__(self, source: FolderSource) -> None:
        self.items, self.model, self.seed = source.items, source.model, source.seed
        self.rank, self.world_size = source.rank, source.world_size

    def __len__(self) -> int:
        return 1 << 62  # endless; indexed by stream position

    def __getitem__(self, n: int) -> tuple[TrainSample, float]:
        t = time.process_time()
        epoch, i = _global_index(n, self.rank, self.world_size, len(self.items), self.seed)
        rng = np.random.default_rng([self.seed, epoch, i])
        sample = load_item(self.items[i], self.model, rng, augment=True)
        return sample, time.process_time() - t


def _as_is(x: Any) -> Any:
    return x


class FolderSource:
    """The (frame, CAV) items of the OPV2V-format scenarios under `data` as augmented
    training samples, epoch after epoch (order permuted per epoch; item i of epoch e
    augmented with the RNG seeded by (seed, e, i)); workers > 0 load ahead in processes."""

    def __init__(
        self,
        data: Path,
        model: ModelConfig,
        *,
        seed: int = 0,
        workers: int = 1,
        rank: int = 0,
        world_size: int = 1,
    ) -> None:
        if not 0 <= rank < world_size:
            raise ConfigError(f"FolderSource: need 0 <= rank < world_size: {rank}, {world_size}")
        self.data, self.model, self.seed, self.workers = Path(data), model, seed, workers
        self.rank, self.world_size = rank, world_size
        self.items: list[Item] = list_items(self.data)
        self.position = 0
        self._worker_s = 0.0

    def __len__(self) -> int:
        """Items per epoch (all ranks)."""
        return len(self.items)

    def __iter__(self) -> Iterator[TrainSample]:
        dataset = _Positions(self)
        if self.workers == 0:
            for n in itertools.count(self.position):
                sample, _ = dataset[n]
                self.position = n + 1
                yield sample
        loader = DataLoader(
            dataset,
            batch_size=None,
            sampler=itertools.count(self.position),
            num_workers=self.workers,
            multiprocessing_context="spawn",
            prefetch_factor=2,
            collate_fn=_as_is,
        )
        for sample, seconds in loader:
            self._worker_s += seconds
            self.position += 1
            yield sample

    @property
    def worker_seconds(self) -> float:
        return self._worker_s

    def state_dict(self) -> dict[str, Any]:
        return {
            "source": "FolderSource",
            "data": str(self.data),
            "items": len(self.items),
            "seed": self.seed,
            "rank": self.rank,
            "world_size": self.world_size,
            "position": self.position,
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        check_state(self.state_dict(), state, ("source", "items", "seed", "rank", "world_size"))
        self.position = int(state["position"])

    def close(self) -> None:
        """Nothing to stop: the loader's workers end with the iterator."""


class ListSource(Generic[T]):
    """The samples of a fixed list, epoch after epoch in an order permuted per epoch, this
    rank's share (sample n: global n * world_size + rank)."""

    def __init__(
        self, values: Sequence[T], *, seed: int = 0, rank: int = 0, world_size: int = 1
    ) -> None:
        if not values:
            raise ConfigError("ListSource: no samples")
        self.values, self.seed = values, seed
        self.rank, self.world_size = rank, world_size
        self.position = 0

    def __iter__(self) -> Iterator[T]:
        for n in itertools.count(self.position):
            _, i = _global_index(n, self.rank, self.world_size, len(self.values), self.seed)
            self.position = n + 1
            yield self.values[i]

    @property
    def worker_seconds(self) -> float:
        return 0.0

    def state_dict(self) -> dict[str, Any]:
        return {
            "source": "ListSource",
            "values": len(self.values),
            "seed": self.seed,
            "rank": self.rank,
            "world_size": self.world_size,
            "position": self.position,
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        check_state(self.state_dict(), state, ("source", "values", "seed", "rank", "world_size"))
        self.position = int(state["position"])

    def close(self) -> None:
        """Nothing to stop."""
