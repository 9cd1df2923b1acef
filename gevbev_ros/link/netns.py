"""The radio link: each vehicle a network namespace, its veth end on a shaped, lossy bridge.

    vehicle ns <tag>-v<i>: lo + radio0 (10.213.0.<i+1>/24), nftables drops `loss` of the UDP
        packets arriving on radio0 (per receiver, per IP packet, before reassembly), tbf
        shapes what radio0 sends (uplink)
    air ns <tag>-air: bridge br0 holding the peer ends <tag>a<i>, tbf on each (downlink)

Traffic to the vehicle's own address stays on its loopback (unshaped); only what goes to
another vehicle crosses two shaped veths. Everything lives in namespaces this run creates, on
addresses assigned there, and is torn down by close() (also after a failure half-way).
netem does not exist in this kernel, so there is no delay emulation: the link's delay is the
queueing and serialisation tbf imposes, its loss nftables' random drop.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
from collections.abc import Sequence
from dataclasses import dataclass, field

__all__ = ["Link", "LinkError", "LinkSpec", "Radio", "parse_link", "preflight"]

SUBNET = "10.213.0"
RADIO_IF = "radio0"


class LinkError(RuntimeError):
    """The link cannot be made here (not root, no namespaces, no nft) or a command failed."""


@dataclass(frozen=True)
class LinkSpec:
    """The radio link of a run: rate (Mbit/s, each direction of each vehicle), loss (fraction
    of UDP packets each receiver drops), queue_ms (tbf queue: the longest a packet waits
    before it is dropped at the sender's link) and mtu (bytes)."""

    rate_mbit: float
    loss: float = 0.0
    queue_ms: float = 400.0
    mtu: int = 1500

    def __post_init__(self) -> None:
        if not 0.05 <= self.rate_mbit <= 10_000:
            raise ValueError(f"link rate {self.rate_mbit} Mbit/s: expected 0.05 .. 10000")
        if not 0.0 <= self.loss < 1.0:
            raise ValueError(f"link loss {self.loss}: expected a fraction in [0, 1)")
        if self.queue_ms <= 0:
            raise ValueError("link queue_ms must be > 0")

    @property
    def burst_bytes(self) -> int:
        """tbf bucket: 2 ms of the rate, at least two full packets."""
        return max(int(self.rate_mbit * 1e6 / 8 * 0.002), 2 * self.mtu + 200)

    @property
    def limit_bytes(self) -> int:
        """tbf queue: queue_ms of the rate, at least 64 KB (one DDS datagram)."""
        return max(int(self.rate_mbit * 1e6 / 8 * self.queue_ms / 1000), 65536 + self.mtu)


_LINK_RE = re.compile(r"^(?P<rate>[\d.]+)\s*(?P<unit>[kmg]?)bit(?P<rest>(,[a-z_]+=[\d.]+)*)$")


def parse_link(text: str) -> LinkSpec:
    """'27mbit', '6mbit,loss=0.05', '500kbit,loss=0.2,queue_ms=200' -> LinkSpec."""
    m = _LINK_RE.match(text.strip().lower())
    if not m:
        raise ValueError(
            f"--link {text!r}: expected RATE[,loss=P][,queue_ms=MS], e.g. 27mbit,loss=0.05"
        )
    scale = {"k": 1e-3, "m": 1.0, "g": 1e3, "": 1e-6}[m.group("unit")]
    options = {"loss": 0.0, "queue_ms": LinkSpec.queue_ms}
    for item in filter(None, m.group("rest").split(",")):
        key, value = item.split("=")
        if key not in options:
            raise ValueError(f"--link {text!r}: unknown option {key!r} (loss, queue_ms)")
        options[key] = float(value)
    return LinkSpec(float(m.group("rate")) * scale, options["loss"], options["queue_ms"])


def preflight() -> None:
    """LinkError with what to do unless this process can make namespaces, shape and drop."""
    if os.geteuid() != 0:
        raise LinkError("the radio link needs root (network namespaces, tc, nftables)")
    for tool, package in (("ip", "iproute2"), ("tc", "iproute2"), ("nft", "nftables")):
        if shutil.which(tool) is None:
            raise LinkError(f"the radio link needs `{tool}`: apt-get install {package} (or make)")
    name = f"gvbprobe{os.getpid() % 100000}"
    probe = subprocess.run(
        ["ip", "netns", "add", name], check=False, capture_output=True, text=True
    )
    if probe.returncode != 0:
        raise LinkError(f"cannot create a network namespace: {probe.stderr.strip()}")
    subprocess.run(["ip", "netns", "delete", name], check=False, capture_output=True)


@dataclass(frozen=True)
class Radio:
    """One vehicle on the link: its namespace, its radio address, the air-side veth end."""

    vehicle: str
    netns: str
    address: str
    air_if: str


@dataclass
class Link:
    """The namespaces, veths, bridge, shaping and loss of one run; use as a context manager
    (or call close()): nothing outlives it."""

    spec: LinkSpec
    vehicles: Sequence[str]
    tag: str = field(default_factory=lambda: f"gvb{os.getpid() % 100000}")
    radios: dict[str, Radio] = field(default_factory=dict)
    _namespaces: list[str] = field(default_factory=list)

    @property
    def air(self) -> str:
        return f"{self.tag}-air"

    def __enter__(self) -> Link:
        try:
            self.open()
        except BaseException:
            self.close()
            raise
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def open(self) -> None:
        preflight()
        if len(self.vehicles) > 250:
            raise LinkError("at most 250 vehicles on one link")
        self._ns_add(self.air)
        self._ip(self.air, "link", "add", "br0", "type", "bridge", "mcast_snooping", "0")
        self._ip(self.air, "link", "set", "br0", "up")
        self._ip(self.air, "link", "set", "lo", "up")
        for i, vehicle in enumerate(self.vehicles):
            ns, air_if, tmp_if = f"{self.tag}-v{i}", f"{self.tag}a{i}", f"{self.tag}r{i}"
            address = f"{SUBNET}.{i + 1}"
            self._ns_add(ns)
            self._ip(self.air, "link", "add", air_if, "type", "veth", "peer", "name", tmp_if)
            self._ip(self.air, "link", "set", tmp_if, "netns", ns)
            self._ip(ns, "link", "set", tmp_if, "name", RADIO_IF)
            self._ip(self.air, "link", "set", air_if, "master", "br0", "up")
            self._ip(ns, "link", "set", "lo", "up")
            self._ip(ns, "addr", "add", f"{address}/24", "dev", RADIO_IF)
            self._ip(ns, "link", "set", RADIO_IF, "mtu", str(self.spec.mtu), "up")
            self._ip(ns, "route", "add", "224.0.0.0/4", "dev", RADIO_IF)  # DDS discovery
            self._shape(ns, RADIO_IF)
            self._shape(self.air, air_if)
            self._drop(ns)
            self.radios[vehicle] = Radio(vehicle, ns, address, air_if)

    def close(self) -> None:
        """Delete every namespace this link made (their veths, bridge, rules go with them)."""
        for ns in reversed(self._namespaces):
            subprocess.run(["ip", "netns", "delete", ns], check=False, capture_output=True)
        self._namespaces.clear()

    def set_loss(self, loss: float) -> None:
        """Change every receiver's loss (a link study reuses the namespaces)."""
        self.spec = LinkSpec(self.spec.rate_mbit, loss, self.spec.queue_ms, self.spec.mtu)
        for radio in self.radios.values():
            _run(["ip", "netns", "exec", radio.netns, "nft", "flush", "ruleset"])
            self._drop(radio.netns)

    def cut(self, vehicle: str, down: bool = True) -> None:
        """Cut (down=True) or restore a vehicle's radio: its air-side veth end goes down/up."""
        self._ip(self.air, "link", "set", self.radios[vehicle].air_if, "down" if down else "up")

    def tx_bytes(self) -> dict[str, int]:
        """Bytes each vehicle's radio has sent into the air so far (interface counters)."""
        return {v: self._counter(r.netns, RADIO_IF, "tx_bytes") for v, r in self.radios.items()}

    def rx_bytes(self) -> dict[str, int]:
        """Bytes each vehicle's radio has received (before the receiver's loss drop)."""
        return {v: self._counter(r.netns, RADIO_IF, "rx_bytes") for v, r in self.radios.items()}

    def exec_prefix(self, vehicle: str) -> list[str]:
        """The command prefix that runs a program inside the vehicle's namespace."""
        return ["ip", "netns", "exec", self.radios[vehicle].netns]

    # ------------------------------------------------------------------ helpers
    def _ns_add(self, ns: str) -> None:
        _run(["ip", "netns", "add", ns])
        self._namespaces.append(ns)

    def _ip(self, ns: str, *args: str) -> None:
        _run(["ip", "-n", ns, *args])

    def _shape(self, ns: str, dev: str) -> None:
        s = self.spec
        _run(
            ["ip", "netns", "exec", ns, "tc", "qdisc", "add", "dev", dev, "root", "tbf",
             "rate", f"{s.rate_mbit * 1e6:.0f}bit", "burst", str(s.burst_bytes),
             "limit", str(s.limit_bytes)]
        )  # fmt: skip

    def _drop(self, ns: str) -> None:
        if self.spec.loss <= 0:
            return
        # prerouting at -500: before IP reassembly (-400), so a lost packet costs a packet
        per_million = round(self.spec.loss * 1_000_000)
        rules = (
            "table inet gevbev_loss {\n"
            " chain radio_in {\n"
            "  type filter hook prerouting priority -500; policy accept;\n"
            f'  iifname "{RADIO_IF}" meta l4proto udp numgen random mod 1000000 < '
            f"{per_million} counter drop\n"
            " }\n"
            "}\n"
        )
        _run(["ip", "netns", "exec", ns, "nft", "-f", "-"], stdin=rules)

    @staticmethod
    def _counter(ns: str, dev: str, name: str) -> int:
        out = _run(["ip", "-n", ns, "-j", "-s", "link", "show", "dev", dev])
        return int(json.loads(out)[0]["stats64"][name.split("_", maxsplit=1)[0]]["bytes"])

    def dropped(self) -> dict[str, int]:
        """Packets each receiver's loss rule dropped so far."""
        out = {}
        for v, r in self.radios.items():
            if self.spec.loss <= 0:
                out[v] = 0
                continue
            text = _run(["ip", "netns", "exec", r.netns, "nft", "list", "table", "inet",
                         "gevbev_loss"])  # fmt: skip
            m = re.search(r"counter packets (\d+)", text)
            out[v] = int(m.group(1)) if m else 0
        return out


def _run(cmd: list[str], stdin: str | None = None) -> str:
    done = subprocess.run(cmd, check=False, input=stdin, capture_output=True, text=True)
    if done.returncode != 0:
        raise LinkError(f"`{' '.join(cmd)}` failed: {done.stderr.strip() or done.stdout.strip()}")
    return done.stdout
