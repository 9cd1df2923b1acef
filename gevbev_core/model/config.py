"""Configuration of the GevBEV backbone: voxel grid, sparse U-Net and height compression."""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

from gevbev_core.errors import ConfigError
from gevbev_core.model.sparse.conv import conv_output_shape

__all__ = ["BackboneConfig", "VoxelGridConfig"]


def _require(cond: bool, message: str) -> None:
    if not cond:
        raise ConfigError(message)


@dataclass(frozen=True, kw_only=True)
class VoxelGridConfig:
    """The stride-1 voxel grid, in the sensor frame (REP-103: x forward, y left, z up), metres.

    A point belongs to the grid if x in [x_range[0], x_range[1]), likewise y and z; voxel
    (z, y, x) index i along an axis covers [min + i * voxel_size, min + (i + 1) * voxel_size).
    Defaults: OPV2V, 0.2 m over x, y in [-50, 50], z in [-3, 3] -> 30 x 500 x 500 cells.
    """

    voxel_size: float = 0.2
    x_range: tuple[float, float] = (-50.0, 50.0)
    y_range: tuple[float, float] = (-50.0, 50.0)
    z_range: tuple[float, float] = (-3.0, 3.0)

    def __post_init__(self) -> None:
        _require(
            math.isfinite(self.voxel_size) and self.voxel_size > 0,
            f"VoxelGridConfig.voxel_size must be a positive number of metres, "
            f"got {self.voxel_size}",
        )
        for name in ("x_range", "y_range", "z_range"):
            lo, hi = getattr(self, name)
            _require(
                hi > lo, f"VoxelGridConfig.{name} must be (min, max) with max > min, got {lo, hi}"
            )
            cells = (hi - lo) / self.voxel_size
            _require(
                abs(cells - round(cells)) < 1e-6,
                f"VoxelGridConfig.{name} {lo, hi} is not a whole number of "
                f"{self.voxel_size} m voxels ({cells:.4f}): adjust the range or the voxel size",
            )

    @property
    def grid_shape(self) -> tuple[int, int, int]:
        """Cells along (z, y, x), the order of the sparse coordinates."""
        return (
            round((self.z_range[1] - self.z_range[0]) / self.voxel_size),
            round((self.y_range[1] - self.y_range[0]) / self.voxel_size),
            round((self.x_range[1] - self.x_range[0]) / self.voxel_size),
        )


@dataclass(frozen=True, kw_only=True)
class BackboneConfig:
    """Channels and geometry of voxelization, sparse U-Net and height compression.

    Defaults are the paper / reference configuration (method.md section 2); `fast()` is the
    CPU-friendly variant measured in platform.md. Level l of the encoder is at stride 2^l.

    - point_mlp: widths of the point MLP of paper Eq. 1 (input 14 = [f, f - voxel mean]).
    - conv1: channels of the stride-1 submanifold conv.
    - encoder: output channels of conv2, conv3, conv4 (strides 2, 4, 8); each block is a
      strided conv followed by two submanifold convs, all to that width ([32, 32, 32],
      [32, 64, 64], [64, 128, 128] in the reference's [in, mid, out] notation).
    - decoder: widths of the inverse-conv blocks back to strides 4, 2, 1; the stride-4 and
      stride-2 outputs are P4 and P2 of the heads.
    - p1_channels: output width of the stride-1 decoder block and of the final stride-1
      layer; P0 = [that, point embedding] has p1_channels + point_mlp[-1] channels (64).
    - down_kernel: kernel of the stride-2 convs: 3 (paper, padding 1; grows the active set)
      or 2 (padding 0; does not grow it, as MinkowskiEngine's kernel-2 pooling).
    - decoder_stride1: whether the stride-1 decoder level is computed. Without it, P0 is
      [Linear-BN-ReLU of P2 at the point's stride-2 voxel, point embedding] (saves ~35 % of
      the decoder; no head reads stride 1 voxels).
    - bev_strides: the decoder levels height-compressed into the two BEV maps, (map, detection):
      (2, 4) (default: P2 feeds the road and object heads, P4 the detection head) or (1, 2)
      (the stride-1 output p1 and stride 2: for voxels twice as large, the same BEV cell sizes
      with one 3D level fewer at full resolution; needs decoder_stride1).
    - p2_compress_steps / p4_compress_steps: z kernel = z stride of each height-compression
      conv of the map / detection level; their product must equal the z extent at that
      level's stride (15 and 8 for the default grid).
    - p2_compress_channels / p4_compress_channels: output width of each compression conv.
    - leaky_slope: negative slope of LeakyReLU; bn_momentum: BatchNorm momentum (reference 0.1).
    """

    grid: VoxelGridConfig = field(default_factory=VoxelGridConfig)
    point_mlp: tuple[int, ...] = (32, 32)
    conv1: int = 32
    encoder: tuple[int, int, int] = (32, 64, 128)
    decoder: tuple[int, int, int] = (64, 64, 64)
    p1_channels: int = 32
    down_kernel: int = 3
    decoder_stride1: bool = True
    bev_strides: tuple[int, int] = (2, 4)
    p2_compress_steps: tuple[int, ...] = (3, 5)
    p2_compress_channels: tuple[int, ...] = (64, 64)
    p4_compress_steps: tuple[int, ...] = (8,)
    p4_compress_channels: tuple[int, ...] = (64,)
    leaky_slope: float = 0.01
    bn_momentum: float = 0.1

    def __post_init__(self) -> None:
        positive = [("conv1", self.conv1), ("p1_channels", self.p1_channels)]
        positive += [(f"point_mlp[{i}]", c) for i, c in enumerate(self.point_mlp)]
        positive += [(f"encoder[{i}]", c) for i, c in enumerate(self.encoder)]
        positive += [(f"decoder[{i}]", c) for i, c in enumerate(self.decoder)]
        for name, value in positive:
            _require(
                isinstance(value, int) and value > 0,
                f"BackboneConfig.{name} must be a positive int, got {value!r}",
            )
        _require(len(self.point_mlp) >= 1, "BackboneConfig.point_mlp needs at least one layer")
        _require(
            len(self.encoder) == 3 and len(self.decoder) == 3,
            "BackboneConfig.encoder and .decoder need 3 entries (strides 2, 4, 8 / 4, 2, 1)",
        )
        _require(
            self.down_kernel in (2, 3),
            f"BackboneConfig.down_kernel must be 2 or 3, got {self.down_kernel!r}",
        )
        _require(0.0 <= self.leaky_slope < 1.0, "BackboneConfig.leaky_slope must be in [0, 1)")
        _require(0.0 < self.bn_momentum <= 1.0, "BackboneConfig.bn_momentum must be in (0, 1]")
        _require(
            tuple(self.bev_strides) in ((2, 4), (1, 2)),
            f"BackboneConfig.bev_strides must be (2, 4) or (1, 2), got {self.bev_strides!r}",
        )
        _require(
            self.bev_strides[0] != 1 or self.decoder_stride1,
            "BackboneConfig.bev_strides (1, 2) needs decoder_stride1 (the stride-1 output)",
        )
        shapes = self.level_shapes()
        for name, stride, steps, chans in (
            (
                "p2_compress",
                self.bev_strides[0],
                self.p2_compress_steps,
                self.p2_compress_channels,
            ),
            (
                "p4_compress",
                self.bev_strides[1],
                self.p4_compress_steps,
                self.p4_compress_channels,
            ),
        ):
            _require(
                len(steps) >= 1 and len(steps) == len(chans),
                f"BackboneConfig.{name}_steps and _channels need the same length >= 1, "
                f"got {steps} and {chans}",
            )
            _require(
                all(isinstance(c, int) and c > 0 for c in chans),
                f"BackboneConfig.{name}_channels must be positive ints, got {chans}",
            )
            nz = shapes[stride.bit_length() - 1][0]
            _require(
                math.prod(steps) == nz and all(s >= 1 for s in steps),
                f"BackboneConfig.{name}_steps {steps} must multiply to the {nz} z cells at "
                f"stride {stride} (z range {self.grid.z_range}, voxel {self.grid.voxel_size} m)",
            )

    @property
    def down_padding(self) -> int:
        """Padding of the stride-2 convs: 1 for kernel 3, 0 for kernel 2."""
        return 1 if self.down_kernel == 3 else 0

    def level_shapes(self) -> list[tuple[int, ...]]:
        """Spatial (z, y, x) extents at strides 1, 2, 4, 8."""
        shapes: list[tuple[int, ...]] = [self.grid.grid_shape]
        k, p = self.down_kernel, self.down_padding
        for _ in range(3):
            shapes.append(conv_output_shape(shapes[-1], (k,) * 3, (2,) * 3, (p,) * 3, (1,) * 3))
        return shapes

    @property
    def p0_channels(self) -> int:
        """Width of the per-point features P0."""
        return self.p1_channels + self.point_mlp[-1]

    @property
    def p2_channels(self) -> int:
        return self.p2_compress_channels[-1]

    @property
    def p4_channels(self) -> int:
        return self.p4_compress_channels[-1]

    @staticmethod
    def paper() -> BackboneConfig:
        """The paper / reference configuration (the defaults)."""
        return BackboneConfig()

    @staticmethod
    def fast() -> BackboneConfig:
        """CPU variant: kernel-2 downsampling, half U-Net widths, no stride-1 decoder level.

        P0, P2 and P4 keep the paper's widths (64), so heads work with either configuration.
        """
        return BackboneConfig(
            conv1=16,
            encoder=(16, 32, 64),
            decoder=(32, 32, 32),
            down_kernel=2,
            decoder_stride1=False,
        )

    @staticmethod
    def from_dict(data: Mapping[str, Any], *, source: str = "<dict>") -> BackboneConfig:
        """Build from a mapping (e.g. parsed YAML); lists become tuples; `grid` is a mapping.

        Unknown keys raise ConfigError naming `source`, so typos do not pass silently.
        """
        known = {f.name for f in dataclasses.fields(BackboneConfig)}
        unknown = sorted(set(data) - known)
        _require(not unknown, f"{source}: unknown backbone keys {unknown}; known: {sorted(known)}")
        kwargs: dict[str, Any] = {}
        for key, value in data.items():
            if key == "grid":
                _require(isinstance(value, Mapping), f"{source}: backbone.grid must be a mapping")
                gknown = {f.name for f in dataclasses.fields(VoxelGridConfig)}
                gunknown = sorted(set(value) - gknown)
                _require(not gunknown, f"{source}: unknown backbone.grid keys {gunknown}")
                gargs: dict[str, Any] = {
                    k: tuple(v) if isinstance(v, list) else v for k, v in value.items()
                }
                kwargs[key] = VoxelGridConfig(**gargs)
            else:
                kwargs[key] = tuple(value) if isinstance(value, list) else value
        try:
            return BackboneConfig(**kwargs)
        except TypeError as exc:
            raise ConfigError(f"{source}: bad backbone configuration: {exc}") from exc
