"""FolderSource: epochs of permuted items, the same samples with loader processes as without,
a resumed source continues at its position, ranks share out the single-process order."""

from __future__ import annotations

import itertools
from pathlib import Path

import numpy as np
import pytest

from gevbev_core.errors import ConfigError
from gevbev_core.train.source import FolderSource, ListSource
from tests.gevbev_core.train.tiny import tiny_model


def _points(source: FolderSource, n: int) -> list[np.ndarray]:
    try:
        return [s.sample.points for s in itertools.islice(source, n)]
    finally:
        source.close()


def test_folder_source_with_workers_resumes_and_shards(scene: Path) -> None:
    model = tiny_model()
    ref = _points(FolderSource(scene, model, seed=1, workers=0), 5)
    assert len({len(p) for p in ref[:2]}) == 2  # epoch 0: both CAVs once
    for got, want in zip(
        _points(FolderSource(scene, model, seed=1, workers=1), 5), ref, strict=True
    ):
        np.testing.assert_array_equal(got, want)
    resumed = FolderSource(scene, model, seed=1, workers=0)
    resumed.load_state_dict({**resumed.state_dict(), "position": 3})
    np.testing.assert_array_equal(_points(resumed, 1)[0], ref[3])
    rank1 = FolderSource(scene, model, seed=1, workers=0, rank=1, world_size=2)
    for got, want in zip(_points(rank1, 2), ref[1::2], strict=False):
        np.testing.assert_array_equal(got, want)
    with pytest.raises(ConfigError, match="seed"):
        resumed.load_state_dict({**FolderSource(scene, model, seed=2).state_dict()})


def test_list_source_visits_every_value_once_per_epoch() -> None:
    source = ListSource(list(range(5)), seed=3)
    first = list(itertools.islice(source, 10))
    assert sorted(first[:5]) == sorted(first[5:]) == [0, 1, 2, 3, 4] and first[:5] != first[5:]
    assert source.state_dict()["position"] == 10
