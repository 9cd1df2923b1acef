"""StreamSource: fresh towns in memory, sharded, exactly resumable, and shut down cleanly."""

from __future__ import annotations

import itertools
import os
import signal
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from gevbev_core.data.synth import scenario_seed
from gevbev_core.errors import ConfigError
from gevbev_core.model.gevbev import ModelConfig
from gevbev_core.train.data import TrainSample
from gevbev_core.train.stream import StreamConfig, StreamError, StreamSource, _items, towns_seen

#: 2 towns per round, 2 frames of each, 2 CAVs: 8 samples per round, 32-beam clouds.
TINY = StreamConfig(seed=5, pool=2, frames_per_town=2, frame_stride=3, cavs=2, beams=(32,),
                    lidar=("carla", "material"), workers=0, prefetch=2)  # fmt: skip


def _take(source: StreamSource, n: int) -> list[TrainSample]:
    return list(itertools.islice(source, n))


def _same(a: TrainSample, b: TrainSample) -> bool:
    return (
        a.sample.scenario == b.sample.scenario
        and a.sample.cav_ids == b.sample.cav_ids
        and np.array_equal(a.sample.points, b.sample.points)
        and np.array_equal(a.sample.intensity, b.sample.intensity)
        and np.array_equal(a.sample.boxes.data, b.sample.boxes.data)
        and np.array_equal(a.road.xy, b.road.xy)
        and np.array_equal(a.object.labels, b.object.labels)
    )


def _alive(pid: int) -> bool:
    """The process exists and is not a zombie."""
    try:
        state = Path(f"/proc/{pid}/stat").read_text().split(")")[-1].split()[0]
    except FileNotFoundError:
        return False
    return state != "Z"


@pytest.fixture(scope="module")
def reference() -> list[TrainSample]:
    """The first 11 samples (a round and a bit), generated in this process."""
    with StreamSource(ModelConfig(), TINY) as s:
        out = _take(s, 11)
        assert s.position == 11 and s.towns_seen == towns_seen(TINY, 0, 1, 11)
    return out


def test_stream_mixes_towns_and_resumes_exactly_in_worker_processes(
    reference: list[TrainSample],
) -> None:
    names = [r.sample.scenario for r in reference]
    # Round 0 holds towns 0 and 1 (2 frames x 2 CAVs each, permuted); round 1 towns 2 and 3.
    assert sorted(set(names[:8])) == ["stream5_0000000", "stream5_0000001"]
    assert names[8] == names[9] and set(names[8:]) <= {"stream5_0000002", "stream5_0000003"}
    assert all(names.count(n) == 4 for n in set(names[:8]))
    assert (
        len({(r.sample.scenario, r.sample.frame_index, r.sample.cav_ids) for r in reference}) == 11
    )
    assert all(r.sample.is_free_space.any() and len(r.road) and len(r.object) for r in reference)
    # 5 samples from one worker; a new source with 2 workers resumes from the state.
    with StreamSource(ModelConfig(), replace(TINY, workers=1)) as a:
        first = _take(a, 5)
        state = a.state_dict()
    assert state["position"] == 5 and state["towns_seen"] == 2
    with pytest.raises(ConfigError, match="config"):
        StreamSource(ModelConfig(), replace(TINY, seed=6)).load_state_dict(state)
    with pytest.raises(ConfigError, match="rank"):
        StreamSource(ModelConfig(), TINY, rank=1, world_size=2).load_state_dict(state)
    c = StreamSource(ModelConfig(), replace(TINY, workers=2))  # workers do not change samples
    c.load_state_dict(state)
    try:
        rest = _take(c, 6)
        pids = c.worker_pids
    finally:
        c.close()
    assert all(_same(x, y) for x, y in zip(first + rest, reference, strict=True))
    assert c.state_dict()["position"] == 11 and not any(_alive(p) for p in pids)


def test_ranks_take_disjoint_towns_of_the_train_split() -> None:
    for rank in (0, 1):
        items = list(itertools.islice(_items(TINY, rank, 2, 0), 40))
        assert {it.g for it in items} == {2 * j + rank for j in range(10)}  # 5 rounds of 2
        with StreamSource(ModelConfig(), TINY, rank=rank, world_size=2) as s:
            got = _take(s, 2)
            gen = s._local
            assert gen is not None
            towns = {g: sc.seed for g, sc in gen.towns.items()}
        (g,) = {int(r.sample.scenario.split("_")[1]) for r in got}
        assert g % 2 == rank and towns == {g: scenario_seed("train", 5, g)}


def test_towns_seen_counts_distinct_towns() -> None:
    cfg = StreamConfig(pool=3, frames_per_town=4, cavs=3)
    items = list(itertools.islice(_items(cfg, 1, 2, 0), 100))
    assert [it.n for it in items] == list(range(100))
    for n in (0, 1, 5, 36, 37, 99, 100):
        assert towns_seen(cfg, 1, 2, n) == len({it.g for it in items[:n]})


def test_a_dead_worker_is_an_error_and_leaves_no_process() -> None:
    s = StreamSource(ModelConfig(), replace(TINY, workers=1))
    it = iter(s)
    next(it)
    (pid,) = s.worker_pids
    os.kill(pid, signal.SIGKILL)
    with pytest.raises(StreamError, match="died"):
        for _ in range(50):
            next(it)
    assert s.worker_pids == [] and not _alive(pid)


# SIGINT back to Python's handler first: a suite started in the background by a shell without
# job control (nohup make test &) runs with SIGINT ignored, and children inherit that.
SCRIPT = """
import itertools, signal, sys, time
signal.signal(signal.SIGINT, signal.default_int_handler)
from gevbev_core.model.gevbev import ModelConfig
from gevbev_core.train.stream import StreamConfig, StreamSource
source = StreamSource(ModelConfig(), StreamConfig(seed=5, pool=2, frames_per_town=2, cavs=2,
                                                  beams=(32,), workers=2, prefetch=2))
for k, sample in enumerate(source):
    if k == 0:
        print(*source.worker_pids, flush=True)
    time.sleep(0.2)  # the training step
"""


def test_ctrl_c_stops_the_trainer_and_its_workers() -> None:
    # Its own session, so that the SIGINT reaches its whole process group as Ctrl-C does.
    proc = subprocess.Popen(
        [sys.executable, "-c", SCRIPT], stdout=subprocess.PIPE, text=True, start_new_session=True
    )
    try:
        assert proc.stdout is not None
        pids = [int(p) for p in proc.stdout.readline().split()]
        assert len(pids) == 2 and all(_alive(p) for p in pids)
        os.killpg(proc.pid, signal.SIGINT)
        # 12 s on an idle 2-core machine (a worker mid-town is joined for up to 10 s, then
        # terminated); the 'over 60 s' of earlier runs was the inherited SIG_IGN above.
        proc.wait(timeout=90)
    finally:
        proc.kill()
    assert proc.returncode != 0
    deadline = time.monotonic() + 10
    while any(_alive(p) for p in pids) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert not any(_alive(p) for p in pids)


def test_gevbev_train_streams_the_beam_counts_it_is_given() -> None:
    import argparse

    from gevbev_core.train.loop import Ranks
    from gevbev_ros.cli_model import _cmd_train, _stage, add_train

    parser = argparse.ArgumentParser()
    add_train(parser)
    for given, beams in ((["--stream-beams", "64,32"], (64, 32)), ([], (64,))):
        args = parser.parse_args(["--stream", "carla,material", "--out", "x.pt", *given])
        _, source, _ = _stage(args, Ranks())
        assert isinstance(source, StreamSource) and source.config.beams == beams
        assert source.config.lidar == ("carla", "material")
    with pytest.raises(SystemExit):
        parser.parse_args(["--stream", "carla", "--out", "x.pt", "--stream-beams", "16"])
    args = parser.parse_args(["--data", "d", "--out", "x.pt", "--stream-beams", "32"])
    assert _cmd_train(args) == 2  # refused: the beams of a stream that is not there
