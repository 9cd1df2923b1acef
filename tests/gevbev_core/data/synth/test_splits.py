"""The split seed scheme: train, validate and test towns and names never coincide."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from gevbev_core.data.synth import (
    SEED_BLOCK,
    SPLITS,
    generate,
    make_town,
    scenario_names,
    scenario_seed,
)
from gevbev_core.errors import ConfigError


def test_each_split_owns_its_seed_block() -> None:
    seen: dict[str, set[int]] = {s: set() for s in SPLITS}
    for seed in (0, 1, 2, 9, 9001, 2**31, 2**40):
        for index in range(12):
            for k, split in enumerate(SPLITS):
                v = scenario_seed(split, seed, index)
                assert k * SEED_BLOCK <= v < (k + 1) * SEED_BLOCK
                seen[split].add(v)
    assert not (seen["train"] & seen["validate"] or seen["train"] & seen["test"])
    assert not seen["validate"] & seen["test"]
    # Within a split every (seed, index) has its own town (84 draws, no repeat).
    assert all(len(v) == 7 * 12 for v in seen.values())


def test_train_keeps_the_seeds_the_shipped_weights_were_trained_on() -> None:
    # RESULTS' training set: `gevbev synth --seed 1 --split train`, before splits had blocks.
    assert [scenario_seed("train", 1, i) for i in range(3)] == [
        1835504127, 1189033389, 1596810411,
    ]  # fmt: skip


def test_same_seed_and_index_give_different_towns_per_split() -> None:
    towns = [make_town(scenario_seed(s, 5, 0)) for s in SPLITS]
    layouts = {(t.ground.material.shape, t.ground.material.tobytes()) for t in towns}
    assert len(layouts) == 3


def test_names_differ_between_splits_and_increase() -> None:
    names = {s: scenario_names(7, 40, s) for s in SPLITS}
    for k, split in enumerate(SPLITS):
        got = names[split]
        assert got == sorted(got) and len(set(got)) == 40
        assert all(int(n[-2:]) % 3 == k for n in got)
    assert not set(names["train"]) & set(names["validate"])
    assert not set(names["validate"]) & set(names["test"])
    assert not set(names["train"]) & set(names["test"])


def test_bad_split_or_seed_is_refused(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="split must be one of"):
        scenario_seed("val", 0, 0)
    with pytest.raises(ConfigError, match=">= 0"):
        scenario_seed("test", -1, 0)
    with pytest.raises(ConfigError, match="split must be one of"):
        generate(tmp_path, scenarios=1, frames=1, cavs=2, seed=0, split="dev", progress=False)


def test_generate_writes_each_split_with_its_own_towns(tmp_path: Path) -> None:
    for split in ("validate", "test"):
        generate(tmp_path, scenarios=1, frames=1, cavs=2, seed=3, beams=32, split=split,
                 points_format="bin", progress=False)  # fmt: skip
    (v,) = (tmp_path / "validate").iterdir()
    (t,) = (tmp_path / "test").iterdir()
    assert v.name != t.name
    cv, ct = (sorted(p.name for p in d.iterdir() if p.is_dir())[0] for d in (v, t))
    pv = np.fromfile(next((v / cv).glob("*.bin")), np.float32)
    pt = np.fromfile(next((t / ct).glob("*.bin")), np.float32)
    assert pv.shape != pt.shape or not np.array_equal(pv, pt)
    protocol = (v / "data_protocol.yaml").read_text()
    assert f"town: synth_{scenario_seed('validate', 3, 0)}" in protocol
