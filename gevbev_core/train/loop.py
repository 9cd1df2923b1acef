"""The one training loop of every stage (stage one, map heads, stage two): AdamW with a
multistep schedule, KL annealing that reaches 1 at the last step, progress with rate and
ETA, time-based checkpoints, exact resume, and data-parallel training under torchrun.

A step takes `batch_size` samples over all processes: rank r of W takes batch_size / W of
its source (sample n of rank r is global sample n * W + r, so the step sees the same
samples whatever W), in micro-batches of `micro_batch` whose gradients are averaged, across
ranks by one all-reduce after the backward passes (average_gradients: what
DistributedDataParallel does, without its overlap of communication and backward; DDP's
reducer gave this model other gradients than the single process in the case of
tests/gevbev_core/train/test_ddp.py). Every random draw of a step comes from generators
seeded by (seed, step, global slot of the micro-batch's first sample): a resumed run, and a
run on more processes (micro_batch 1), draws exactly what the uninterrupted single-process
run draws. The checkpoint holds the model, optimizer, schedule, every rank's source state
(its position) and the record; only rank 0 writes it.
"""

from __future__ import annotations

import dataclasses
import math
import os
import time
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np
import torch
import torch.distributed as dist
from torch import Tensor, nn

from gevbev_core.errors import ConfigError
from gevbev_core.evidential.loss import annealing_coefficient
from gevbev_core.model.checkpoint import read_checkpoint, save_checkpoint
from gevbev_core.model.gevbev import GevBEV
from gevbev_core.train.source import SampleSource

__all__ = [
    "EXECUTION",
    "Ranks",
    "Stage",
    "TrainConfig",
    "adamw_multistep",
    "average_gradients",
    "init_distributed",
    "run",
    "train_device",
]

#: TrainConfig fields that change how a run executes, not what it computes: free on resume.
EXECUTION = (
    "threads",
    "log_every",
    "checkpoint_minutes",
    "stop_after_steps",
    "stop_after_minutes",
    "stop_after_cpu_hours",
    "device",
)


@dataclass(frozen=True, kw_only=True)
class TrainConfig:
    """One training run of any stage.

    steps: optimizer steps of batch_size samples (all processes together); micro_batch:
    samples per forward pass (0: a process's whole share of the batch in one). AdamW
    (paper: lr 1e-3, weight decay 0.01, betas (0.95, 0.999)), lr x gamma at the milestone
    fractions of the run (paper: epochs 20 and 45 of 50), gradient norm clipped at `clip`.
    annealing: the fraction of the run over which the KL weight rises, lambda =
    min(1, ((step + 1) / steps) / annealing): 1 at the last step whatever the run's length.
    Execution (may differ on resume): threads (torch CPU threads), log_every (steps),
    checkpoint_minutes (wall clock between checkpoints), stop_after_steps /
    stop_after_minutes (end this invocation early with a checkpoint, 0: run to the end),
    stop_after_cpu_hours (end the run once its CPU time, all invocations and processes as the
    checkpoint counts it, reaches this: an exact budget; a resumed run past it trains no
    step), device (auto | cpu | cuda).
    """

    steps: int = 2000
    batch_size: int = 2
    micro_batch: int = 0
    lr: float = 1e-3
    weight_decay: float = 0.01
    betas: tuple[float, float] = (0.95, 0.999)
    milestones: tuple[float, ...] = (0.4, 0.9)
    gamma: float = 0.1
    clip: float = 10.0
    annealing: float = 1.0
    seed: int = 0
    threads: int = 1
    log_every: int = 20
    checkpoint_minutes: float = 10.0
    stop_after_steps: int = 0
    stop_after_minutes: float = 0.0
    stop_after_cpu_hours: float = 0.0
    device: str = "auto"

    def __post_init__(self) -> None:
        checks = (
            (self.steps >= 1, f"steps must be >= 1, got {self.steps}"),
            (self.batch_size >= 1, f"batch_size must be >= 1, got {self.batch_size}"),
            (self.micro_batch >= 0, f"micro_batch must be >= 0, got {self.micro_batch}"),
            (self.lr > 0, f"lr must be > 0, got {self.lr}"),
            (0 < self.annealing <= 1, f"annealing must be in (0, 1], got {self.annealing}"),
            (self.threads >= 1, f"threads must be >= 1, got {self.threads}"),
            (self.log_every >= 1, f"log_every must be >= 1, got {self.log_every}"),
            (self.checkpoint_minutes > 0, "checkpoint_minutes must be > 0"),
            (self.stop_after_cpu_hours >= 0, "stop_after_cpu_hours must be >= 0"),
        )
        for ok, what in checks:
            if not ok:
                raise ConfigError(f"TrainConfig: {what}")

    def content(self) -> dict[str, Any]:
        """The fields that decide what the run computes (a resumed run must keep them)."""
        return _content(dataclasses.asdict(self))


def _content(fields: dict[str, Any]) -> dict[str, Any]:
    """TrainConfig fields without the execution ones, tuples as lists."""
    return {
        k: list(v) if isinstance(v, tuple) else v for k, v in fields.items() if k not in EXECUTION
    }


class Stage(Protocol):
    """What a training stage gives the loop. model: the whole model (checkpointed);
    module: its trained part; name: one, heads or two; setup_seconds: CPU
    seconds spent building the stage (stage two's cache). prepare() sets the train / eval
    modes; loss(net, batch, ...) runs `net` (the module) on a micro-batch;
    summary(terms) is the log line's part; record() adds the stage's fields to the
    checkpoint."""

    name: str
    model: GevBEV
    module: nn.Module
    setup_seconds: float

    def prepare(self) -> None: ...

    def loss(
        self,
        net: nn.Module,
        batch: list[Any],
        *,
        kl_weight: float,
        generator: torch.Generator,
        rng: np.random.Generator,
        device: torch.device,
    ) -> tuple[Tensor, dict[str, float]]: ...

    def summary(self, terms: dict[str, float]) -> str: ...

    def record(self) -> dict[str, Any]: ...


@dataclass(frozen=True)
class Ranks:
    """This process's place in the run: rank of world_size processes, its device."""

    rank: int = 0
    world_size: int = 1
    device: torch.device = field(default_factory=lambda: torch.device("cpu"))


def train_device(name: str) -> torch.device:
    """The torch device of a device name: auto (CUDA when torch sees it, else the CPU), cpu,
    cuda or cuda:N; ConfigError naming what is missing when CUDA is asked for and absent."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        device = torch.device(name)
    except RuntimeError as exc:
        raise ConfigError(f"--device {name!r}: not a device (auto, cpu, cuda, cuda:N)") from exc
    if device.type == "cuda" and not torch.cuda.is_available():
        build = f"CUDA {torch.version.cuda}" if torch.version.cuda else "a CPU-only build"
        raise ConfigError(
            f"--device {name}: torch {torch.__version__} ({build}) sees no CUDA device; "
            "install a CUDA build of torch on a machine with an NVIDIA GPU, or use --device cpu"
        )
    if device.type not in ("cpu", "cuda"):
        raise ConfigError(f"--device {name!r}: only cpu and cuda are supported")
    return device


def init_distributed(device_name: str) -> Ranks:
    """Under torchrun (WORLD_SIZE > 1): join the process group (nccl for CUDA tensors, one
    GPU per LOCAL_RANK, gloo for CPU tensors); otherwise rank 0 of 1."""
    device = train_device(device_name)
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return Ranks(0, 1, device)
    if device.type == "cuda":
        device = torch.device("cuda", int(os.environ.get("LOCAL_RANK", "0")))
        torch.cuda.set_device(device)
    if not dist.is_initialized():
        # The loop's small collectives (gradient flags, logged terms, CPU time) are CPU
        # tensors: gloo carries those, nccl the gradients on the GPU.
        dist.init_process_group("cpu:gloo,cuda:nccl" if device.type == "cuda" else "gloo")
    return Ranks(dist.get_rank(), dist.get_world_size(), device)


def average_gradients(params: list[nn.Parameter], world_size: int) -> None:
    """Every process's gradients replaced by their mean over the processes, in one
    all-reduce of all of them flattened. A parameter without a gradient in every process
    keeps none (AdamW leaves it alone, as in a single process); one with a gradient in
    some process counts as zeros in the others."""
    has = torch.tensor([p.grad is not None for p in params], dtype=torch.int32)
    dist.all_reduce(has, op=dist.ReduceOp.MAX)
    used = [p for p, h in zip(params, has.tolist(), strict=True) if h]
    grads = [p.grad if p.grad is not None else torch.zeros_like(p) for p in used]
    if not grads:
        return
    flat = torch.cat([g.reshape(-1) for g in grads])
    dist.all_reduce(flat)
    flat /= world_size
    offset = 0
    for p in used:
        n = p.numel()
        p.grad = flat[offset : offset + n].view_as(p).clone()
        offset += n


def adamw_multistep(
    params: Iterable[nn.Parameter], config: TrainConfig
) -> tuple[torch.optim.AdamW, torch.optim.lr_scheduler.MultiStepLR]:
    """AdamW over params and lr x gamma at the milestone fractions of config.steps."""
    optimizer = torch.optim.AdamW(
        params, lr=config.lr, betas=config.betas, weight_decay=config.weight_decay
    )
    bounds = [int(m * config.steps) for m in config.milestones]
    scheduler = torch.optim.lr_scheduler.MultiStepLR(optimizer, bounds, gamma=config.gamma)
    return optimizer, scheduler


def _seeds(seed: int, step: int, slot: int) -> tuple[int, int, np.random.Generator]:
    """The torch seed, the detection generator's seed and the numpy RNG of one micro-batch."""
    a, b = np.random.SeedSequence([seed, 0x7A1, step, slot]).generate_state(2)
    return int(a), int(b), np.random.default_rng(np.random.SeedSequence([seed, step, slot]))


class _Terms:
    """Sums of the logged terms over micro-batches (NaNs skipped), reduced over ranks."""

    def __init__(self) -> None:
        self.sums: dict[str, float] = {}
        self.counts: dict[str, int] = {}

    def add(self, terms: dict[str, float]) -> None:
        for k, v in terms.items():
            if not math.isnan(v):
                self.sums[k] = self.sums.get(k, 0.0) + v
                self.counts[k] = self.counts.get(k, 0) + 1

    def means(self, keys: list[str], distributed: bool) -> dict[str, float]:
        t = torch.tensor(
            [self.sums.get(k, 0.0) for k in keys] + [self.counts.get(k, 0) for k in keys],
            dtype=torch.float64,
        )
        if distributed:
            dist.all_reduce(t)
        n = len(keys)
        return {k: float(t[i] / t[n + i]) if t[n + i] else math.nan for i, k in enumerate(keys)}


def _resume(out: Path, stage: Stage, config: TrainConfig, ranks: Ranks) -> dict[str, Any] | None:
    """The checkpoint at `out` if there is one, checked to continue this very run."""
    if not out.exists():
        return None
    # On the CPU: load_state_dict moves the tensors onto the parameters' device, and AdamW's
    # step counters must stay CPU scalars (on the GPU each read would synchronise).
    state = read_checkpoint(out)
    want = {
        "stage": stage.name,
        "model_config": stage.model.config.to_dict(),
        "world_size": ranks.world_size,
    }
    for key, value in want.items():
        if state.get(key) != value:
            raise ConfigError(
                f"{out}: a checkpoint with another {key} ({state.get(key)!r}, this run "
                f"{value!r}) is there; resume with the same settings or move it away"
            )
    mine, theirs = config.content(), _content(state.get("train_config") or {})
    diff = sorted(k for k in mine if theirs.get(k) != mine[k])
    if diff:
        raise ConfigError(
            f"{out}: was trained with other settings ({', '.join(diff)}: "
            f"{[theirs.get(k) for k in diff]}, this run {[mine[k] for k in diff]}); resume "
            "with the same settings or move it away"
        )
    return state


def run(
    stage: Stage,
    source: SampleSource[Any],
    out: Path,
    config: TrainConfig,
    *,
    ranks: Ranks = Ranks(),
    log: Callable[[str], None] = print,
) -> dict[str, Any]:
    """Train `stage` on `source` to config.steps, checkpointing to `out` and resuming from
    it when it exists (same stage, model, content settings and process count). Returns
    {"step", "done", "history", "budget_reached"}; every rank returns the same."""
    if (source.rank, source.world_size) != (ranks.rank, ranks.world_size):
        raise ConfigError(
            f"run: the source is rank {source.rank} of {source.world_size}, this process "
            f"{ranks.rank} of {ranks.world_size}"
        )
    world, rank, device = ranks.world_size, ranks.rank, ranks.device
    if config.batch_size % world:
        raise ConfigError(f"batch size {config.batch_size} is not a multiple of {world} processes")
    local = config.batch_size // world
    micro = config.micro_batch or local
    if local % micro:
        raise ConfigError(f"micro-batch {micro} does not divide {local} samples per process")
    torch.set_num_threads(config.threads)
    stage.model.to(device)
    params = [p for p in stage.module.parameters() if p.requires_grad]
    optimizer, scheduler = adamw_multistep(params, config)
    step, history, cpu_before, wall_before = 0, [], 0.0, 0.0
    state = _resume(Path(out), stage, config, ranks)
    if state is not None:
        stage.model.load_state_dict(state["model"])
        optimizer.load_state_dict(state["optimizer"])
        scheduler.load_state_dict(state["scheduler"])
        source.load_state_dict(state["sources"][rank])
        step, history = int(state["step"]), list(state["history"])
        cpu_before, wall_before = float(state["cpu_seconds"]), float(state["wall_seconds"])
        log(f"resuming {out} at step {step}/{config.steps}")
    distributed = world > 1
    stage.prepare()
    log(
        f"training stage {stage.name} ({stage.model.config.variant}): steps {step} -> "
        f"{config.steps} of {config.batch_size} samples ({world} process(es), micro-batch "
        f"{micro}), device {device}, checkpoint every {config.checkpoint_minutes:g} min -> {out}"
    )
    cpu0, wall0, start_step = time.process_time(), time.monotonic(), step
    last_save = wall0
    terms, keys = _Terms(), None
    it: Iterator[Any] = iter(source)

    def cpu_seconds() -> float:
        t = torch.tensor([time.process_time() - cpu0 + source.worker_seconds], dtype=torch.float64)
        if distributed:
            dist.all_reduce(t)
        return cpu_before + stage.setup_seconds + float(t)

    def checkpoint() -> None:
        sources = [source.state_dict()]
        if distributed:
            sources = [None] * world  # type: ignore[list-item]
            dist.all_gather_object(sources, source.state_dict())
        cpu = cpu_seconds()
        if rank != 0:
            return
        towns = [s.get("towns_seen") for s in sources]
        save_checkpoint(
            Path(out),
            {
                "model_config": stage.model.config.to_dict(),
                "model": stage.model.state_dict(),
                "stage": stage.name,
                "train_config": dataclasses.asdict(config),
                "step": step,
                "samples_seen": step * config.batch_size,
                "cpu_seconds": cpu,
                "wall_seconds": wall_before + time.monotonic() - wall0,
                "towns_seen": sum(towns) if None not in towns else None,
                "data": {k: v for k, v in sources[0].items() if k not in ("position", "rank")},
                "world_size": world,
                "history": history,
                "optimizer": optimizer.state_dict(),
                "scheduler": scheduler.state_dict(),
                "sources": sources,
                **stage.record(),
            },
        )

    def over_budget() -> bool:
        # every rank calls it (cpu_seconds is a collective); all get the same sum
        return bool(config.stop_after_cpu_hours) and (
            cpu_seconds() >= 3600 * config.stop_after_cpu_hours
        )

    stopped_by_budget = over_budget()  # a resumed run past its budget trains no step
    try:
        while step < config.steps and not stopped_by_budget:
            batch = [next(it) for _ in range(local)]
            kl = annealing_coefficient((step + 1) / config.steps, config.annealing)
            optimizer.zero_grad(set_to_none=True)
            n_micro = local // micro
            for i in range(n_micro):
                torch_seed, det_seed, rng = _seeds(config.seed, step, i * micro * world + rank)
                torch.manual_seed(torch_seed)
                generator = torch.Generator().manual_seed(det_seed)
                loss, t = stage.loss(
                    stage.module,
                    batch[i * micro : (i + 1) * micro],
                    kl_weight=kl,
                    generator=generator,
                    rng=rng,
                    device=device,
                )
                (loss / n_micro).backward()  # type: ignore[no-untyped-call]
                terms.add({**t, "loss": float(loss.detach())})
            if distributed:
                average_gradients(params, world)
            torch.nn.utils.clip_grad_norm_(params, config.clip)
            optimizer.step()
            scheduler.step()
            step += 1
            now = time.monotonic()
            if step % config.log_every == 0 or step == config.steps:
                keys = keys or sorted(terms.sums)
                mean = terms.means(keys, distributed)
                cpu = cpu_seconds()
                history.append(
                    {
                        "step": step,
                        "samples": step * config.batch_size,
                        "cpu_hours": round(cpu / 3600, 4),
                        "kl_weight": kl,
                        **mean,
                    }
                )
                rate = (step - start_step) * config.batch_size / (now - wall0)
                eta = (config.steps - step) * config.batch_size / rate
                log(
                    f"step {step}/{config.steps} lr {scheduler.get_last_lr()[0]:.1e} kl "
                    f"{kl:.3f} loss {mean['loss']:.4f} ({stage.summary(mean)}) "
                    f"{rate:.2f} samples/s, {cpu / 3600:.2f} CPU-h, ETA {eta / 60:.0f} min"
                )
                terms = _Terms()
            stopped_by_budget = over_budget()
            flags = torch.tensor(
                [
                    now - last_save >= 60 * config.checkpoint_minutes,
                    (config.stop_after_steps and step - start_step >= config.stop_after_steps)
                    or (
                        config.stop_after_minutes and now - wall0 >= 60 * config.stop_after_minutes
                    )
                    or stopped_by_budget,
                ],
                dtype=torch.int64,
            )
            if distributed:
                dist.broadcast(flags, 0)  # rank 0's clock decides for all
            if bool(flags[0]) or bool(flags[1]) or step == config.steps:
                checkpoint()
                last_save = time.monotonic()
            if bool(flags[1]):
                break
    finally:
        close = getattr(it, "close", None)
        if close is not None:
            close()
        source.close()
    done = step >= config.steps
    why = f" (CPU budget {config.stop_after_cpu_hours:g} h reached)" if stopped_by_budget else ""
    log(
        f"{'done' if done else 'stopped'}: step {step}/{config.steps} in "
        f"{(time.monotonic() - wall0) / 60:.1f} min -> {out}{why}"
    )
    return {"step": step, "done": done, "history": history, "budget_reached": stopped_by_budget}
