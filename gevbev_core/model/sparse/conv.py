"""Sparse convolution that is correct on multi-threaded CPU: spconv's index pairs, torch's math."""

from __future__ import annotations

import functools
import itertools
import math
import weakref
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, ClassVar

import torch
from torch import Tensor, nn

from gevbev_core.model.sparse.pairs_torch import torch_indice_pairs

__all__ = [
    "IndiceCache",
    "IndicePairs",
    "SparseConv2d",
    "SparseConv3d",
    "SparseInverseConv2d",
    "SparseInverseConv3d",
    "SparseTensor",
    "SubMConv2d",
    "SubMConv3d",
    "conv_output_shape",
    "ensure_spconv_cpu_patched",
    "get_indice_pairs",
    "sparse_conv_features",
]

_PATCH_MARK = "_gevbev_cpu_stream_patch"


def ensure_spconv_cpu_patched() -> None:
    """Make spconv 2.3.x importable and differentiable on a CPU-only torch; idempotent.

    spconv's `get_current_stream()` calls `torch.cuda.current_stream()`, which raises "Torch not
    compiled with CUDA enabled" on a CPU build; its backward pass (`indice_conv_backward`) calls
    it unconditionally. This replaces the function, in every spconv module that imported it by
    name (`spconv.pytorch.cppcore`, `.ops`, `.hash`, `.utils`), with one that returns stream 0
    (the CPU "stream") when CUDA is unavailable and the real current stream otherwise. Only the
    module attributes of this process change; site-packages is never edited.

    Our own convolutions below only use spconv to build index pairs, which does not need the
    patch on CPU; the patch is what lets spconv's own modules (used as a cross-check in the
    tests, and by anyone who wants them) run a backward pass. Remember that spconv's own CPU
    convolution is only correct with `torch.set_num_threads(1)`.
    """
    from spconv.pytorch import cppcore

    if getattr(cppcore, _PATCH_MARK, False):
        return
    import spconv.pytorch.hash as sp_hash
    import spconv.pytorch.ops as sp_ops
    import spconv.pytorch.utils as sp_utils

    original: Callable[[], int] = cppcore.get_current_stream

    def get_current_stream() -> int:
        if torch.cuda.is_available():
            return original()
        return 0

    for module in (cppcore, sp_ops, sp_hash, sp_utils):
        module.get_current_stream = get_current_stream
    setattr(cppcore, _PATCH_MARK, True)


def _tuple(value: int | Sequence[int], ndim: int, name: str) -> tuple[int, ...]:
    if isinstance(value, int):
        return (value,) * ndim
    out = tuple(int(v) for v in value)
    if len(out) != ndim:
        raise ValueError(f"{name} must have {ndim} entries, got {value!r}")
    return out


def conv_output_shape(
    in_shape: Sequence[int],
    kernel_size: Sequence[int],
    stride: Sequence[int],
    padding: Sequence[int],
    dilation: Sequence[int],
) -> tuple[int, ...]:
    """Output extent per axis of a regular sparse conv that never drops an input site.

    torch's floor-mode extent floor((n + 2p - d(k - 1) - 1) / s) + 1, grown where the last
    input cell n - 1 would otherwise feed no output (for kernels at least as wide as the
    stride): 15 cells, kernel 2, stride 2 give 8 (torch: 7, losing cell 14); kernel 3,
    stride 2, padding 1 on 30 cells give 15, as torch.
    """
    out = []
    for n, k, s, p, d in zip(in_shape, kernel_size, stride, padding, dilation, strict=True):
        floor_mode = (n + 2 * p - d * (k - 1) - 1) // s + 1
        # smallest o with o * s - p + d * (k - 1) >= n - 1, i.e. covering the last cell
        last = -(-(n - 1 + p - d * (k - 1)) // s)
        out.append(max(floor_mode, last + 1, 1))
    return tuple(out)


@dataclass(frozen=True, eq=False)
class IndicePairs:
    """Neighbour pairs of one conv: for kernel offset k, input row in_idx[k][j] feeds output row
    out_idx[k][j] (int64 tensors of equal length).

    Offsets are numbered row-major over the kernel axes (slowest first, e.g. z, y, x), the order
    of the weight's kernel axes. in_coords / out_coords are the exact coordinate tensors the pairs
    were built for; an inverse conv maps out_coords back onto in_coords with the same pairs.
    """

    in_idx: tuple[Tensor, ...]
    out_idx: tuple[Tensor, ...]
    in_coords: Tensor
    out_coords: Tensor
    in_spatial_shape: tuple[int, ...]
    out_spatial_shape: tuple[int, ...]
    kernel_size: tuple[int, ...]
    stride: tuple[int, ...]
    padding: tuple[int, ...]
    dilation: tuple[int, ...]
    subm: bool

    @property
    def kernel_volume(self) -> int:
        return math.prod(self.kernel_size)


class IndiceCache:
    """Index pairs shared by all tensors of one forward pass, by key (as spconv's indice_key).

    A submanifold conv stores its pairs under its key and later convs with the same key on the
    same coordinates reuse them; a downsampling conv stores its pairs so that the matching
    inverse conv can map back. An entry is only valid for the very coordinate tensor it was
    built on, which is checked on every lookup.
    """

    def __init__(self) -> None:
        self._pairs: dict[str, IndicePairs] = {}

    def get(self, key: str) -> IndicePairs | None:
        return self._pairs.get(key)

    def put(self, key: str, pairs: IndicePairs) -> None:
        self._pairs[key] = pairs

    def __contains__(self, key: object) -> bool:
        return key in self._pairs

    def __len__(self) -> int:
        return len(self._pairs)


@dataclass(frozen=True, eq=False)
class SparseTensor:
    """Active sites of a batched sparse grid.

    features: float[N, C]; coords: int32[N, 1 + D] = (batch, axis_0, ..., axis_{D-1}) with the
    slowest axis first, (b, z, y, x) in 3D and (b, y, x) in 2D; every coordinate lies in
    [0, spatial_shape) and rows are unique. indice_cache is shared, not copied, by tensors
    derived from this one.
    """

    features: Tensor
    coords: Tensor
    spatial_shape: tuple[int, ...]
    batch_size: int
    indice_cache: IndiceCache = field(default_factory=IndiceCache)

    def __post_init__(self) -> None:
        if self.coords.ndim != 2 or self.coords.shape[1] != len(self.spatial_shape) + 1:
            raise ValueError(
                f"SparseTensor.coords must be [N, {len(self.spatial_shape) + 1}] for spatial "
                f"shape {self.spatial_shape}, got {tuple(self.coords.shape)}"
            )
        if self.coords.dtype != torch.int32:
            raise ValueError(f"SparseTensor.coords must be int32, got {self.coords.dtype}")
        if self.features.ndim != 2 or self.features.shape[0] != self.coords.shape[0]:
            raise ValueError(
                f"SparseTensor.features must be [{self.coords.shape[0]}, C], "
                f"got {tuple(self.features.shape)}"
            )

    @property
    def ndim(self) -> int:
        """Number of spatial axes D."""
        return len(self.spatial_shape)

    @property
    def num_sites(self) -> int:
        return int(self.coords.shape[0])

    def replace_features(self, features: Tensor) -> SparseTensor:
        """Same sites (and index cache), new float[N, C'] features."""
        return SparseTensor(
            features, self.coords, self.spatial_shape, self.batch_size, self.indice_cache
        )

    def dense(self) -> Tensor:
        """Float[B, C, *spatial_shape], zeros at inactive sites (for tests and dense heads)."""
        channels = self.features.shape[1]
        out = self.features.new_zeros((self.batch_size, *self.spatial_shape, channels))
        index = tuple(self.coords[:, i].long() for i in range(self.coords.shape[1]))
        out[index] = self.features
        return out.movedim(-1, 1).contiguous()


@functools.cache
def _spconv_is_cpu_only() -> bool:
    from spconv.core_cc.csrc.sparse.all import SpconvOps

    return bool(SpconvOps.is_cpu_only_build())


def _use_torch_pairs(coords: Tensor) -> bool:
    """Build pairs with pairs_torch (on the device) instead of spconv: for CUDA coordinates
    when spconv has no CUDA kernels (the PyPI wheel)."""
    return bool(coords.is_cuda) and _spconv_is_cpu_only()


def get_indice_pairs(
    coords: Tensor,
    batch_size: int,
    spatial_shape: Sequence[int],
    *,
    kernel_size: Sequence[int],
    stride: Sequence[int],
    padding: Sequence[int],
    dilation: Sequence[int],
    subm: bool,
) -> IndicePairs:
    """Index pairs of a sparse conv on int32[N, 1 + D] coords: built by spconv's C++ code,
    or by torch ops on the GPU where spconv has no CUDA kernels (pairs_torch).

    Submanifold: outputs are the input sites, kernel centred (odd kernels only). Regular: output
    sites are every site of the output grid (see conv_output_shape) whose receptive field holds
    an active input, input = output * stride - padding + offset * dilation.
    """
    ndim = len(spatial_shape)
    ksize, strd = list(kernel_size), list(stride)
    pad, dil = list(padding), list(dilation)
    out_shape = (
        tuple(spatial_shape) if subm else conv_output_shape(spatial_shape, ksize, strd, pad, dil)
    )
    kv = math.prod(ksize)
    if coords.shape[0] == 0:
        empty = torch.zeros(0, dtype=torch.int64, device=coords.device)
        in_idx, out_idx = [empty] * kv, [empty] * kv
        out_coords = coords if subm else coords.new_zeros((0, ndim + 1))
    elif _use_torch_pairs(coords):
        in_idx, out_idx, out_coords = torch_indice_pairs(
            coords,
            spatial_shape,
            out_shape,
            kernel_size=ksize,
            stride=strd,
            padding=pad,
            dilation=dil,
            subm=subm,
        )
    else:
        in_idx, out_idx, out_coords = _spconv_pairs(
            coords, batch_size, spatial_shape, out_shape, ksize, strd, pad, dil, subm
        )
    return IndicePairs(
        tuple(in_idx),
        tuple(out_idx),
        coords,
        coords if subm else out_coords,
        tuple(spatial_shape),
        out_shape,
        tuple(ksize),
        tuple(strd),
        tuple(pad),
        tuple(dil),
        subm,
    )


def _spconv_pairs(  # noqa: PLR0917 (get_indice_pairs' geometry, passed on)
    coords: Tensor,
    batch_size: int,
    spatial_shape: Sequence[int],
    out_shape: tuple[int, ...],
    ksize: list[int],
    strd: list[int],
    pad: list[int],
    dil: list[int],
    subm: bool,
) -> tuple[list[Tensor], list[Tensor], Tensor]:
    """get_indice_pairs by spconv (CPU coords): per offset in / out rows, output sites.

    spconv stores only the first half of a submanifold kernel (its pairs are symmetric) and
    skips the centre; both are expanded here, so every offset has explicit pairs.
    """
    from spconv.core import ConvAlgo
    from spconv.pytorch import ops

    ensure_spconv_cpu_patched()
    call_shape = list(spatial_shape)
    if not subm:
        # spconv uses floor mode: hand it the smallest input extent for which floor mode gives
        # our output extent; coordinates stay below the real extent, so nothing else changes.
        call_shape = [
            max((o - 1) * s - 2 * p + d * (k - 1) + 1, n)
            for o, k, s, p, d, n in zip(
                out_shape, ksize, strd, pad, dil, spatial_shape, strict=True
            )
        ]
    kv = math.prod(ksize)
    out_coords, pairs, counts = ops.get_indice_pairs(
        coords.contiguous(),
        batch_size,
        call_shape,
        ConvAlgo.Native,
        ksize,
        strd,
        pad,
        dil,
        [0] * len(spatial_shape),
        subm=subm,
        transpose=False,
    )
    counts_list = [int(c) for c in counts.tolist()]
    pairs64 = pairs.to(dtype=torch.int64)
    in_idx: list[Tensor] = []
    out_idx: list[Tensor] = []
    center = kv // 2
    for k in range(kv):
        if subm and k == center:
            ident = torch.arange(coords.shape[0], dtype=torch.int64, device=coords.device)
            in_idx.append(ident)
            out_idx.append(ident)
            continue
        n = counts_list[kv - 1 - k] if subm and k > center else counts_list[k]
        in_idx.append(pairs64[0, k, :n])
        out_idx.append(pairs64[1, k, :n])
    return in_idx, out_idx, out_coords


def sparse_conv_features(
    features: Tensor, weight: Tensor, pairs: IndicePairs, inverse: bool = False
) -> Tensor:
    """Gather / matmul / scatter-add of one sparse conv in plain torch (autograd-safe).

    features: float[N_in, C_in]; weight: float[C_out, *kernel, C_in] (spconv's KRSC layout).
    Forward: out[o] = sum over pairs (i, o) of offset k of weight[:, k, :] @ features[i], over
    pairs.out_coords rows. inverse=True runs the pairs backwards (a transposed conv onto
    pairs.in_coords). Returns float[N_out, C_out]. Every op is a torch op, whose CPU kernels
    are thread-safe, unlike spconv's own CPU scatter-add.

    Pair-major: only the P real pairs are gathered and multiplied, offset by offset (one GEMM
    each on contiguous rows), and summed into the outputs by index_add_; a submanifold conv's
    centre offset is a dense matmul. Training and inference run the same forward. LiDAR sites
    have about a third of their 27 neighbours, so this does ~1 / 3 of the work of a
    neighbour table with a zero row per missing one.
    """
    c_out, c_in = weight.shape[0], weight.shape[-1]
    kv = pairs.kernel_volume
    if features.shape[1] != c_in:
        raise ValueError(f"sparse conv expects {c_in} input channels, got {features.shape[1]}")
    w = weight.reshape(c_out, kv, c_in).permute(1, 2, 0)  # [kv, C_in, C_out]
    plan = _pair_plan(pairs, inverse)
    if plan.src.numel() == 0 and plan.centre is None:
        # No pair at all (e.g. an empty batch): the output is zero, but keep it in the autograd
        # graph (zero gradients) so that a loss over an empty batch can still run backward.
        return features.new_zeros((plan.num_dst, c_in)) @ w[0] + features.sum() * 0.0
    if torch.is_grad_enabled() and (features.requires_grad or weight.requires_grad):
        out_t: Tensor = _PairConv.apply(features, w, plan)  # type: ignore[no-untyped-call]
        return out_t
    return _pair_forward(features, w, plan)


@dataclass(frozen=True, eq=False)
class _PairPlan:
    """The pairs of one conv in one direction, all offsets in one list: rows
    bounds[k]:bounds[k + 1] of src / dst (int64[P]) are offset k's (source row -> output row).
    centre: a submanifold conv's identity offset, left out of src / dst, else None."""

    src: Tensor
    dst: Tensor
    bounds: tuple[int, ...]
    centre: int | None
    num_src: int
    num_dst: int


_PLANS: weakref.WeakKeyDictionary[IndicePairs, dict[bool, _PairPlan]] = weakref.WeakKeyDictionary()


def _pair_plan(pairs: IndicePairs, inverse: bool) -> _PairPlan:
    """The _PairPlan of `pairs` run forwards or inverse; cached per pairs and direction."""
    cached = _PLANS.setdefault(pairs, {})
    if inverse in cached:
        return cached[inverse]
    src, dst = (pairs.out_idx, pairs.in_idx) if inverse else (pairs.in_idx, pairs.out_idx)
    num_src, num_dst = pairs.in_coords.shape[0], pairs.out_coords.shape[0]
    if inverse:
        num_src, num_dst = num_dst, num_src
    centre = pairs.kernel_volume // 2 if pairs.subm else None
    if centre is not None and not (
        torch.equal(src[centre], torch.arange(num_src, device=src[centre].device))
        and torch.equal(dst[centre], src[centre])
    ):
        raise ValueError("submanifold pairs: the centre offset must map every site onto itself")
    keep = [k for k in range(pairs.kernel_volume) if k != centre]
    counts = [int(src[k].numel()) if k in keep else 0 for k in range(pairs.kernel_volume)]
    bounds = (0, *itertools.accumulate(counts))
    device = pairs.in_coords.device
    cat = (
        (torch.cat([src[k] for k in keep]), torch.cat([dst[k] for k in keep]))
        if keep
        else (torch.zeros(0, dtype=torch.int64, device=device),) * 2
    )
    cached[inverse] = _PairPlan(cat[0], cat[1], bounds, centre, num_src, num_dst)
    return cached[inverse]


def _pair_forward(features: Tensor, w: Tensor, plan: _PairPlan) -> Tensor:
    """float[num_dst, C_out]: offset by offset through two reused buffers (fewer large
    allocations, which this kind of VM backs lazily and slowly; one gather of all pairs made
    the backbone ~10 % slower at inference)."""
    if plan.centre is not None:
        out = features @ w[plan.centre]
    else:
        out = features.new_zeros((plan.num_dst, w.shape[2]))
    b = plan.bounds
    most = max(b[k + 1] - b[k] for k in range(w.shape[0]))
    gather_buf = features.new_empty((most, w.shape[1]))
    mm_buf = features.new_empty((most, w.shape[2]))
    for k in range(w.shape[0]):
        n = b[k + 1] - b[k]
        if n:
            torch.index_select(features, 0, plan.src[b[k] : b[k + 1]], out=gather_buf[:n])
            torch.mm(gather_buf[:n], w[k], out=mm_buf[:n])
            out.index_add_(0, plan.dst[b[k] : b[k + 1]], mm_buf[:n])
    return out


class _PairConv(torch.autograd.Function):
    """The pair-major conv with its own backward: grad_in = one index_add over src of
    (grad_out[dst] @ w_k^T), grad_w_k = features[src_k]^T @ grad_out[dst_k] (the gather
    recomputed per offset instead of kept from the forward). No double backward."""

    @staticmethod
    def forward(ctx: Any, features: Tensor, w: Tensor, plan: _PairPlan) -> Tensor:
        ctx.save_for_backward(features, w)
        ctx.plan = plan
        return _pair_forward(features, w, plan)

    @staticmethod
    def backward(ctx: Any, grad_out: Tensor) -> tuple[Tensor | None, Tensor | None, None]:
        features, w = ctx.saved_tensors
        plan: _PairPlan = ctx.plan
        b, c = plan.bounds, plan.centre
        grad_out = grad_out.contiguous()
        grad_rows = grad_out.index_select(0, plan.dst)  # [P, C_out]
        grad_in = grad_w = None
        if ctx.needs_input_grad[0]:
            grad_gathered = grad_rows.new_empty((grad_rows.shape[0], w.shape[1]))
            for k in range(w.shape[0]):
                if b[k + 1] > b[k]:
                    rows = slice(b[k], b[k + 1])
                    torch.mm(grad_rows[rows], w[k].t(), out=grad_gathered[rows])
            if c is not None:
                grad_in = grad_out @ w[c].t()
            else:
                grad_in = grad_out.new_zeros((plan.num_src, w.shape[1]))
            grad_in.index_add_(0, plan.src, grad_gathered)
        if ctx.needs_input_grad[1]:
            grad_w = w.new_zeros(w.shape)
            for k in range(w.shape[0]):
                if b[k + 1] > b[k]:
                    rows = slice(b[k], b[k + 1])
                    gathered = features.index_select(0, plan.src[rows])
                    torch.mm(gathered.t(), grad_rows[rows], out=grad_w[k])
            if c is not None:
                grad_w[c] = features.t() @ grad_out
        return grad_in, grad_w, None


class _SparseConvNd(nn.Module):
    """Shared implementation of the sparse convs below; weight float[C_out, *kernel, C_in].

    A subclass is its NDIM (2 or 3) and kind: SUBM (submanifold), INVERSE (back onto the sites
    of the conv stored under indice_key) or neither (regular, strided or expanding).
    """

    NDIM: ClassVar[int] = 3
    SUBM: ClassVar[bool] = False
    INVERSE: ClassVar[bool] = False

    def __init__(
        self,
        in_channels: int,
        out_channels: int,
        kernel_size: int | Sequence[int],
        *,
        stride: int | Sequence[int] = 1,
        padding: int | Sequence[int] = 0,
        dilation: int | Sequence[int] = 1,
        bias: bool = False,
        indice_key: str | None = None,
    ) -> None:
        super().__init__()
        ndim, subm, inverse = self.NDIM, self.SUBM, self.INVERSE
        self.ndim = ndim
        self.in_channels = in_channels
        self.out_channels = out_channels
        self.kernel_size = _tuple(kernel_size, ndim, "kernel_size")
        self.stride = _tuple(stride, ndim, "stride")
        self.padding = _tuple(padding, ndim, "padding")
        self.dilation = _tuple(dilation, ndim, "dilation")
        self.subm = subm
        self.inverse = inverse
        self.indice_key = indice_key
        if subm and (
            any(k % 2 == 0 for k in self.kernel_size) or any(s != 1 for s in self.stride)
        ):
            raise ValueError(
                f"a submanifold conv needs odd kernels and stride 1, got kernel "
                f"{self.kernel_size}, stride {self.stride}"
            )
        if inverse and indice_key is None:
            raise ValueError("an inverse conv needs the indice_key of the conv it inverts")
        self.weight = nn.Parameter(torch.empty(out_channels, *self.kernel_size, in_channels))
        self.bias = nn.Parameter(torch.empty(out_channels)) if bias else None
        self.reset_parameters()

    def reset_parameters(self) -> None:
        """Uniform with standard deviation 1 / sqrt(fan-in), fan-in = C_in * kernel volume."""
        fan_in = self.in_channels * math.prod(self.kernel_size)
        bound = 1.0 / math.sqrt(fan_in)
        nn.init.uniform_(self.weight, -math.sqrt(3.0) * bound, math.sqrt(3.0) * bound)
        if self.bias is not None:
            nn.init.uniform_(self.bias, -bound, bound)

    def extra_repr(self) -> str:
        kind = "subm" if self.subm else ("inverse" if self.inverse else "regular")
        return (
            f"{self.in_channels}, {self.out_channels}, kernel={self.kernel_size}, "
            f"stride={self.stride}, padding={self.padding}, {kind}, key={self.indice_key}"
        )

    def _pairs(self, x: SparseTensor) -> IndicePairs:
        cache = x.indice_cache
        key = self.indice_key
        if self.inverse:
            assert key is not None
            pairs = cache.get(key)
            if pairs is None:
                raise KeyError(
                    f"inverse conv: no pairs under indice_key {key!r}; run the forward conv "
                    f"with that key on the same tensor chain first"
                )
            if pairs.out_coords is not x.coords:
                raise ValueError(
                    f"inverse conv {key!r}: the input is not on the sites that conv produced"
                )
            if pairs.kernel_size != self.kernel_size:
                raise ValueError(
                    f"inverse conv {key!r}: kernel {self.kernel_size} != {pairs.kernel_size}"
                )
            return pairs
        if key is not None:
            cached = cache.get(key)
            if cached is not None and cached.in_coords is x.coords:
                if (
                    cached.kernel_size != self.kernel_size
                    or cached.stride != self.stride
                    or cached.subm != self.subm
                    or (not self.subm and cached.padding != self.padding)
                    or cached.dilation != self.dilation
                ):
                    raise ValueError(
                        f"indice_key {key!r} is shared by convs of different geometry: give "
                        f"each geometry its own key"
                    )
                return cached
        padding = tuple((k // 2) * d for k, d in zip(self.kernel_size, self.dilation, strict=True))
        pairs = get_indice_pairs(
            x.coords,
            x.batch_size,
            x.spatial_shape,
            kernel_size=self.kernel_size,
            stride=self.stride,
            padding=padding if self.subm else self.padding,
            dilation=self.dilation,
            subm=self.subm,
        )
        if key is not None:
            cache.put(key, pairs)
        return pairs

    def forward(self, x: SparseTensor) -> SparseTensor:
        if x.ndim != self.ndim:
            raise ValueError(f"{type(self).__name__} expects {self.ndim}-D input, got {x.ndim}")
        pairs = self._pairs(x)
        out = sparse_conv_features(x.features, self.weight, pairs, inverse=self.inverse)
        if self.bias is not None:
            out = out + self.bias
        if self.inverse:
            coords, shape = pairs.in_coords, pairs.in_spatial_shape
        else:
            coords, shape = pairs.out_coords, pairs.out_spatial_shape
        return SparseTensor(out, coords, shape, x.batch_size, x.indice_cache)


class SubMConv3d(_SparseConvNd):
    """Submanifold 3D conv: outputs on the input sites only, kernel centred (padding ignored)."""

    NDIM = 3
    SUBM = True


class SparseConv3d(_SparseConvNd):
    """Regular 3D conv (strided downsampling, height compression); see conv_output_shape."""

    NDIM = 3


class SparseInverseConv3d(_SparseConvNd):
    """Inverse of the SparseConv3d stored under `indice_key`: back onto that conv's input sites.

    kernel_size must equal the inverted conv's; stride and padding come from its pairs.
    Equivalent to a dense conv_transpose3d gathered at the original sites.
    """

    NDIM = 3
    INVERSE = True


class SubMConv2d(_SparseConvNd):
    """Submanifold 2D conv on (b, y, x) sites (padding ignored)."""

    NDIM = 2
    SUBM = True


class SparseConv2d(_SparseConvNd):
    """Regular 2D conv; with stride 1 and padding k // 2 it EXPANDS the active set by k // 2
    cells around every site (coordinate expansion of the distribution head), clipped to the grid.
    """

    NDIM = 2


class SparseInverseConv2d(_SparseConvNd):
    """Inverse of the SparseConv2d stored under `indice_key`."""

    NDIM = 2
    INVERSE = True
