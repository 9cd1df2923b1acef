"""GevBEV distribution head: coordinate expansion, per-centre evidence and Gaussians, its loss."""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Literal

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from gevbev_core.errors import ConfigError
from gevbev_core.evidential.field import EvidenceField
from gevbev_core.evidential.loss import ANNEALING_EPOCHS, cross_entropy_loss, edl_mse_loss
from gevbev_core.model.heads.dist_draw import cell_rows, gauss_draw
from gevbev_core.model.heads.dist_expand import CoordinateExpansion, batch_norm_any
from gevbev_core.model.heads.dist_fields import SoftmaxField, evidence_fields, softmax_fields
from gevbev_core.model.sparse.compress import Sparse2D, cells_to_metric

__all__ = [
    "CoordinateExpansion",
    "DistHeadConfig",
    "DistOutput",
    "DistributionHead",
    "Variant",
]

Variant = Literal["gevbev", "evibev", "bev"]
_VARIANTS = ("gevbev", "evibev", "bev")


def _require(cond: bool, message: str) -> None:
    if not cond:
        raise ConfigError(message)


@dataclass(frozen=True, kw_only=True)
class DistHeadConfig:
    """Configuration of one distribution head (road or objects); defaults = the reference.

    - variant: "gevbev" (evidence + spatial Gaussians, EDL loss), "evibev" (evidence on the
      centre cells only, EDL loss) or "bev" (softmax logits on the centre cells, cross-entropy;
      uncertainty = normalised entropy). The paper's ablations.
    - in_channels: width of P2 (64); channels: width of the expansion convs (reference 32);
      hidden: width of the Linear-BN-ReLU-Linear output MLP (reference 32).
    - expansion_kernels: kernel of each coordinate-expanding 2D sparse conv (reference
      (5, 5, 3)); each grows the active set by k // 2 cells (0.4 m) on every side, a square
      (Chebyshev) dilation: 2 + 2 + 1 = 5 cells = 2.0 m in total, as the reference (its config
      says "receptive field: 2.0m"; MinkowskiEngine scales kernel offsets by the tensor stride,
      so its kernel 5 at stride 2 also spans +-2 P2 cells). method.md's "about 1.2 m" matches
      neither; 1.0 m would be the growth counted in 0.2 m voxels.
    - nu: range (m) of a centre's Gaussian and of the observed rule (2.0).
    - sigma0: added to the standard deviations, sigma = act(s) + sigma0 (0.1 m, reference).
    - dropout: probability that a centre is dropped in training (point sampling module, 0.5).
    - max_centres: in training, at most this many centres (after dropout) reach the output MLP
      and the loss (random subset): bounds memory on merged multi-CAV batches.
    - activation: "relu" (paper and reference) or "softplus" for evidence and sigma terms.
      ReLU is the default because exact zeros matter downstream: a centre with no evidence gives
      u = 1, and the CPM response rule (u_coop < 1) shares only cells with some evidence; with
      softplus every observed cell would carry evidence. The risk: an output column that is
      negative at every centre gets no gradient and stays dead (a dead sigma term still leaves
      sigma0). The BN in front of the last Linear keeps its inputs centred, so at start about
      half the centres are live per column; loss() reports the fraction of centres with no
      evidence at all ("zero_evidence") to watch for it, and softplus is there if it happens.
    - executor: how the expansion convs run, "dense" (masked dense conv2d) or "sparse"
      (gather / matmul / scatter on spconv index pairs). Both are the same regular sparse conv
      (same weights, same output sites; tested equal); dense is the default because the
      expansion fills ~95 % of a 64-beam P2 grid, where it was 10-20x faster on this machine
      (see CoordinateExpansion).
    - leaky_slope / bn_momentum: LeakyReLU slope and BN momentum of the expansion blocks.
    """

    variant: Variant = "gevbev"
    in_channels: int = 64
    channels: int = 32
    hidden: int = 32
    expansion_kernels: tuple[int, ...] = (5, 5, 3)
    nu: float = 2.0
    sigma0: float = 0.1
    dropout: float = 0.5
    max_centres: int = 300_000
    activation: Literal["relu", "softplus"] = "relu"
    executor: Literal["sparse", "dense"] = "dense"
    leaky_slope: float = 0.01
    bn_momentum: float = 0.1

    def __post_init__(self) -> None:
        _require(
            self.variant in _VARIANTS,
            f"DistHeadConfig.variant must be one of {_VARIANTS}, got {self.variant!r}",
        )
        for name in ("in_channels", "channels", "hidden", "max_centres"):
            value = getattr(self, name)
            _require(
                isinstance(value, int) and value > 0,
                f"DistHeadConfig.{name} must be a positive int, got {value!r}",
            )
        _require(
            all(isinstance(k, int) and k >= 1 and k % 2 == 1 for k in self.expansion_kernels),
            f"DistHeadConfig.expansion_kernels must be odd positive ints (centred kernels), "
            f"got {self.expansion_kernels!r}",
        )
        _require(
            math.isfinite(self.nu) and self.nu > 0,
            f"DistHeadConfig.nu must be > 0 m, got {self.nu}",
        )
        _require(
            math.isfinite(self.sigma0) and self.sigma0 > 0,
            f"DistHeadConfig.sigma0 must be > 0 m (it keeps every Gaussian alive), "
            f"got {self.sigma0}",
        )
        _require(
            0.0 <= self.dropout < 1.0, f"DistHeadConfig.dropout must be in [0, 1): {self.dropout}"
        )
        _require(
            self.activation in ("relu", "softplus"),
            f"DistHeadConfig.activation must be 'relu' or 'softplus', got {self.activation!r}",
        )
        _require(
            self.executor in ("sparse", "dense"),
            f"DistHeadConfig.executor must be 'sparse' or 'dense', got {self.executor!r}",
        )
        _require(0.0 <= self.leaky_slope < 1.0, "DistHeadConfig.leaky_slope must be in [0, 1)")
        _require(0.0 < self.bn_momentum <= 1.0, "DistHeadConfig.bn_momentum must be in (0, 1]")

    @staticmethod
    def from_dict(data: Mapping[str, Any], *, source: str = "<dict>") -> DistHeadConfig:
        """Build from a mapping (e.g. parsed YAML); lists become tuples; unknown keys raise
        ConfigError naming `source`."""
        known = {f.name for f in dataclasses.fields(DistHeadConfig)}
        unknown = sorted(set(data) - known)
        _require(
            not unknown,
            f"{source}: unknown distribution-head keys {unknown}; known: {sorted(known)}",
        )
        kwargs: dict[str, Any] = {
            k: tuple(v) if isinstance(v, list) else v for k, v in data.items()
        }
        try:
            return DistHeadConfig(**kwargs)
        except TypeError as exc:
            raise ConfigError(f"{source}: bad distribution-head configuration: {exc}") from exc

    @property
    def growth_cells(self) -> int:
        """Cells (0.4 m at P2) the expansion adds on every side of an active cell."""
        return sum(k // 2 for k in self.expansion_kernels)

    @property
    def num_outputs(self) -> int:
        """Values per centre: 2 evidences + 4 std terms (gevbev) or 2 (evibev, bev)."""
        return 6 if self.variant == "gevbev" else 2


@dataclass(frozen=True, eq=False)
class DistOutput:
    """Per-centre predictions of a distribution head; N centres, rows sorted by (b, y, x).

    - batch: int64[N] sample index; centers: float32[N, 2] cell-centre (x, y), metres, in the
      sensor / ego frame of the sample (the P2 grid's frame).
    - evidence: float[N, 2] = (o_fg, o_bg) >= 0 (gevbev, evibev), else None.
    - sigmas: float[N, 4] = (sx_fg, sy_fg, sx_bg, sy_bg) >= sigma0 (gevbev), else None.
    - logits: float[N, 2] = (fg, bg) softmax logits (bev), else None.
    - batch_size, cell_size (m, the P2 cells), nu (m); num_sites: active cells after the
      expansion, before dropout (N <= num_sites; equal in eval mode).
    """

    variant: Variant
    batch: Tensor
    centers: Tensor
    evidence: Tensor | None
    sigmas: Tensor | None
    logits: Tensor | None
    batch_size: int
    cell_size: float
    nu: float
    num_sites: int

    def __len__(self) -> int:
        return int(self.batch.shape[0])

    def scores(self) -> Tensor:
        """Float[N, 2] of what the variant predicts: evidence, or logits for bev."""
        out = self.logits if self.variant == "bev" else self.evidence
        assert out is not None
        return out


def _check_cell_anchor(out_cell: float, origin: tuple[float, float]) -> None:
    """The Gaussian-free variants look targets up in origin-anchored cells (EvidenceField's
    rule): that equals the P2 cell only when the grid origin is a whole number of cells."""
    for o in origin:
        k = o / out_cell
        _require(
            abs(k - round(k)) < 1e-6,
            f"distribution head: P2 grid origin {origin} is not a whole number of "
            f"{out_cell} m cells, so origin-anchored cells (EvidenceField, sigmas=None) would "
            f"not be the P2 cells; align VoxelGridConfig.x_range/y_range to the cell size",
        )


class DistributionHead(nn.Module):
    """One distribution head (road or objects) on the shared, height-compressed P2.

    forward(p2, training) -> DistOutput; loss(out, targets...) -> (loss, terms);
    to_fields(out, frame_ids) -> per-sample EvidenceField (gevbev: with sigmas, evibev:
    sigmas None) or SoftmaxField (bev). `expand` and `predict` are exposed so that two heads
    can share one expansion (the reference shares its expansion convs between road and
    objects): `head.predict(shared.expand(p2), training)`.
    """

    def __init__(self, config: DistHeadConfig | None = None) -> None:
        super().__init__()
        self.config = cfg = config if config is not None else DistHeadConfig()
        self.expansion = CoordinateExpansion(
            cfg.in_channels,
            cfg.channels,
            cfg.expansion_kernels,
            slope=cfg.leaky_slope,
            momentum=cfg.bn_momentum,
            executor=cfg.executor,
        )
        self.fc1 = nn.Linear(cfg.channels, cfg.hidden, bias=True)
        self.bn1 = nn.BatchNorm1d(cfg.hidden, momentum=cfg.bn_momentum)
        self.fc2 = nn.Linear(cfg.hidden, cfg.num_outputs, bias=True)

    def expand(self, p2: Sparse2D) -> Sparse2D:
        """Coordinate expansion of P2 (float[M, in_channels]) to float[N, channels] sites."""
        if p2.features.shape[1] != self.config.in_channels:
            raise ValueError(
                f"DistributionHead expects P2 with {self.config.in_channels} channels, got "
                f"{p2.features.shape[1]}: set DistHeadConfig.in_channels to the backbone's "
                f"p2_channels"
            )
        out: Sparse2D = self.expansion(p2)
        return out

    def _act(self, x: Tensor) -> Tensor:
        return F.relu(x) if self.config.activation == "relu" else F.softplus(x)

    def predict(self, expanded: Sparse2D, training: bool | None = None) -> DistOutput:
        """Per-centre outputs on already expanded sites; centre dropout when training."""
        cfg = self.config
        training = self.training if training is None else training
        feats = expanded.features
        coords = expanded.coords
        num_sites = int(coords.shape[0])
        if training and num_sites > 0:
            keep = torch.rand(num_sites, device=feats.device) >= cfg.dropout
            rows = torch.nonzero(keep).squeeze(1)
            if rows.numel() > cfg.max_centres:
                pick = torch.randperm(rows.numel(), device=feats.device)[: cfg.max_centres]
                rows = rows[torch.sort(pick).values]
            feats = feats.index_select(0, rows)
            coords = coords.index_select(0, rows)
        h = F.relu(batch_norm_any(self.bn1, self.fc1(feats)))
        raw = self.fc2(h)
        xy = cells_to_metric(coords, expanded.grid)
        evidence = sigmas = logits = None
        if cfg.variant == "bev":
            logits = raw
        else:
            evidence = self._act(raw[:, :2])
            if cfg.variant == "gevbev":
                sigmas = self._act(raw[:, 2:6]) + cfg.sigma0
        return DistOutput(
            variant=cfg.variant,
            batch=coords[:, 0].to(torch.int64),
            centers=xy,
            evidence=evidence,
            sigmas=sigmas,
            logits=logits,
            batch_size=expanded.batch_size,
            cell_size=float(expanded.grid.resolution),
            nu=cfg.nu,
            num_sites=num_sites,
        )

    def forward(self, p2: Sparse2D, training: bool | None = None) -> DistOutput:
        """Expand P2 and predict; `training` (default: the module's mode) enables dropout."""
        if self.config.variant != "gevbev":
            _check_cell_anchor(p2.grid.resolution, (p2.grid.origin_x, p2.grid.origin_y))
        return self.predict(self.expand(p2), training)

    def loss(
        self,
        out: DistOutput,
        target_xy: Tensor,
        target_labels: Tensor,
        target_batch: Tensor,
        *,
        epoch: float,
        annealing_epochs: float = ANNEALING_EPOCHS,
    ) -> tuple[Tensor, dict[str, float]]:
        """Loss of one head at continuous targets, and its terms for logging.

        target_xy: float[M, 2] (m, the frame of out.centers); target_labels: int[M], 1 = fg,
        0 = bg, < 0 ignored; target_batch: int[M] sample index in [0, out.batch_size).
        gevbev draws the evidence at each target from the centres of its sample strictly within
        nu (the differentiable twin of EvidenceField.draw); evibev / bev give a target the
        evidence / logits of the centre whose cell contains it (EvidenceField(sigmas=None)).
        A target trains only where a centre of `out` reaches it (gevbev: one within nu; cell
        variants: one in its cell); others are unobserved (or their cell centre was dropped)
        and are left out. EDL MSE loss with lambda_t = min(1, epoch / annealing_epochs) for
        gevbev / evibev, softmax cross-entropy for bev; mean over the used targets.
        terms: loss, n_targets (labelled), n_used, accuracy (p_fg > p_bg against the label,
        over the used targets; nan when none), zero_evidence (fraction of centres whose two
        evidences are 0: the dead-ReLU watch; nan for bev or no centres).
        """
        xy, labels, batch = _check_targets(target_xy, target_labels, target_batch, out)
        if out.variant == "gevbev":
            assert out.evidence is not None and out.sigmas is not None
            scores, used = gauss_draw(
                out.centers, out.batch, out.evidence, out.sigmas, xy, batch, out.nu
            )
        else:
            rows = cell_rows(out.centers, out.batch, xy, batch, out.cell_size)
            used = rows >= 0
            src = out.scores()
            if src.shape[0] == 0:
                # No centre at all: nothing is reached; keep the graph for backward.
                scores = src.new_zeros((rows.shape[0], 2)) + src.sum() * 0.0
            else:
                scores = src.index_select(0, rows.clamp(min=0))
        sel = used & (labels >= 0)
        scores, lab = scores[sel], labels[sel]
        if out.variant == "bev":
            loss = cross_entropy_loss(scores, lab)
        else:
            loss = edl_mse_loss(scores, lab, epoch=epoch, annealing_epochs=annealing_epochs)
        n_used = int(lab.numel())
        with torch.no_grad():
            pred_fg = scores[:, 0] > scores[:, 1]
            acc = float((pred_fg == (lab == 1)).float().mean()) if n_used else float("nan")
            zero = float("nan")
            if out.evidence is not None and len(out):
                zero = float((out.evidence.detach().amax(dim=1) == 0).float().mean())
        terms = {
            "loss": float(loss.detach()),
            "n_targets": float(int((labels >= 0).sum())),
            "n_used": float(n_used),
            "accuracy": acc,
            "zero_evidence": zero,
        }
        return loss, terms

    def to_fields(
        self, out: DistOutput, frame_ids: Sequence[str]
    ) -> list[EvidenceField] | list[SoftmaxField]:
        """Per-sample numpy fields for inference, one per frame_ids entry (len = batch_size):
        EvidenceField for gevbev (sigmas) and evibev (sigmas None), SoftmaxField for bev.
        `out` must hold every centre (an eval-mode forward: no dropout)."""
        if out.variant == "bev":
            return self.to_softmax_fields(out, frame_ids)
        return self.to_evidence_fields(out, frame_ids)

    def to_evidence_fields(self, out: DistOutput, frame_ids: Sequence[str]) -> list[EvidenceField]:
        """to_fields of the gevbev / evibev variants, typed."""
        _check_full(out, frame_ids, want_bev=False)
        return evidence_fields(
            out.centers,
            out.batch,
            _req(out.evidence),
            out.sigmas,
            frame_ids,
            nu=out.nu,
            cell_size=out.cell_size,
        )

    def to_softmax_fields(self, out: DistOutput, frame_ids: Sequence[str]) -> list[SoftmaxField]:
        """to_fields of the bev variant, typed."""
        _check_full(out, frame_ids, want_bev=True)
        return softmax_fields(
            out.centers, out.batch, _req(out.logits), frame_ids, nu=out.nu, cell_size=out.cell_size
        )


def _check_full(out: DistOutput, frame_ids: Sequence[str], *, want_bev: bool) -> None:
    if (out.variant == "bev") != want_bev:
        kind = "to_softmax_fields" if out.variant == "bev" else "to_evidence_fields"
        raise ValueError(f"DistributionHead: a {out.variant!r} output needs {kind}")
    if len(frame_ids) != out.batch_size:
        raise ValueError(
            f"DistributionHead.to_fields: {len(frame_ids)} frame_ids for a batch of "
            f"{out.batch_size} samples: give one frame id per sample"
        )
    if len(out) != out.num_sites:
        raise ValueError(
            f"DistributionHead.to_fields: the output holds {len(out)} of {out.num_sites} "
            f"centres (training-mode dropout): run the head in eval mode for inference fields"
        )


def _req(t: Tensor | None) -> Tensor:
    assert t is not None
    return t


def _check_targets(
    xy: Tensor, labels: Tensor, batch: Tensor, out: DistOutput
) -> tuple[Tensor, Tensor, Tensor]:
    m = xy.shape[0] if xy.ndim == 2 else -1
    if xy.ndim != 2 or xy.shape[1] != 2 or labels.shape != (m,) or batch.shape != (m,):
        raise ValueError(
            f"DistributionHead.loss: target_xy must be [M, 2] with target_labels and "
            f"target_batch [M]; got {tuple(xy.shape)}, {tuple(labels.shape)}, "
            f"{tuple(batch.shape)}"
        )
    if labels.is_floating_point() or batch.is_floating_point():
        raise ValueError("DistributionHead.loss: target_labels and target_batch must be int")
    batch = batch.to(torch.int64)
    if m and (int(batch.min()) < 0 or int(batch.max()) >= out.batch_size):
        raise ValueError(
            f"DistributionHead.loss: target_batch must lie in [0, {out.batch_size}), got "
            f"[{int(batch.min())}, {int(batch.max())}]"
        )
    if not bool(torch.isfinite(xy).all()):
        raise ValueError("DistributionHead.loss: target_xy has non-finite values")
    return xy, labels.to(torch.int64), batch
