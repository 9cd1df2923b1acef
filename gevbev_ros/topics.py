"""The suite's topic layout: the nodes' private names remapped to the shared topics.

Every node uses private names (~/input/..., ~/output/...); the demo and the launch file wire
them up with these remappings, so the graph keeps the names the bags and the tools use
(/cav_<id>/lidar/points, /cpm/request, /ego/fused_map, ...). docs/dataflow.md draws it.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

__all__ = [
    "CPM_REQUEST",
    "cav_remaps",
    "ego_remaps",
    "monitor_remaps",
    "node_arguments",
    "vehicle_namespace",
]

CPM_REQUEST = "/cpm/request"
EGO = "/ego"


def vehicle_namespace(cav_id: str) -> str:
    """The namespace of one vehicle's nodes: /cav_<id>."""
    return f"/cav_{cav_id}"


def cav_remaps(cav_id: str) -> dict[str, str]:
    """cav_node of vehicle cav_id: its inputs from the bag's topics, its outputs shared."""
    ns = vehicle_namespace(cav_id)
    out = {
        "~/input/points": f"{ns}/lidar/points",
        "~/input/pose": f"{ns}/pose",
        "~/input/cpm_request": CPM_REQUEST,
    }
    for name in ("evidential_map", "proposals", "keypoints"):
        out[f"~/output/{name}"] = f"{ns}/{name}"
    out["~/output/cpm_response"] = f"{ns}/cpm/response"
    for name in ("road_confidence", "road_uncertainty", "boxes"):
        out[f"~/output/viewer/{name}"] = f"{ns}/viewer/{name}"
    return out


def ego_remaps(ego_id: str, cavs: Sequence[str], modes: Sequence[str]) -> dict[str, str]:
    """ego_node of vehicle ego_id: its own cav_node's outputs, the CAVs' responses, /ego/*."""
    ns = vehicle_namespace(ego_id)
    out = {
        "~/input/evidential_map": f"{ns}/evidential_map",
        "~/input/proposals": f"{ns}/proposals",
        "~/input/keypoints": f"{ns}/keypoints",
        "~/input/hd_map": "/gt/road",
        "~/output/cpm_request": CPM_REQUEST,
    }
    for cav in cavs:
        out[f"~/input/cpm_response/cav_{cav}"] = f"{vehicle_namespace(cav)}/cpm/response"
    for name in ("fused_map", "fused_boxes", "stats"):
        out[f"~/output/{name}"] = f"{EGO}/{name}"
    for mode in modes:
        out[f"~/output/by_mode/{mode}/fused_map"] = f"{EGO}/by_mode/{mode}/fused_map"
    for name in ("road_confidence", "road_uncertainty", "boxes"):
        out[f"~/output/viewer/{name}"] = f"{EGO}/viewer/{name}"
    return out


def monitor_remaps(ego_id: str, modes: Sequence[str]) -> dict[str, str]:
    """gt_monitor of the ego: the bag's ground truth, the ego's own and fused maps."""
    out = {
        "~/input/road": "/gt/road",
        "~/input/objects": "/gt/objects",
        "~/input/ego_map": f"{vehicle_namespace(ego_id)}/evidential_map",
        "~/output/evaluation": f"{EGO}/evaluation",
    }
    for mode in modes:
        out[f"~/input/fused_map/{mode}"] = f"{EGO}/by_mode/{mode}/fused_map"
    return out


def node_arguments(
    *,
    namespace: str | None = None,
    remaps: Mapping[str, str] = {},
    params: Mapping[str, object] = {},
) -> list[str]:
    """`--ros-args` command-line arguments: namespace, remappings, -p parameters."""
    args = ["--ros-args"]
    if namespace:
        args += ["-r", f"__ns:={namespace}"]
    for src, dst in remaps.items():
        args += ["-r", f"{src}:={dst}"]
    for key, value in params.items():
        args += ["-p", f"{key}:={_yaml(value)}"]
    return args


def _yaml(value: object) -> str:
    """A parameter value as rcl parses it: lists of text quoted, booleans lower case."""
    if isinstance(value, list | tuple):
        return "[" + ",".join(f"'{v}'" if isinstance(v, str) else _yaml(v) for v in value) + "]"
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str) and value.lower() in _YAML_WORDS:
        return f"'{value}'"  # text, not the boolean or null YAML would read
    return str(value)


_YAML_WORDS = frozenset({"off", "on", "yes", "no", "y", "n", "true", "false", "null", "~"})
