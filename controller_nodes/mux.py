"""The command mux: several controllers, one vehicle (after twist_mux's conventions).

Every source (a controller) publishes on its own topics, ``<topic>/thrust`` and, with tail,
``<topic>/tail_torque`` (default ``<topic>`` = ``controllers/<name>/cmd``); the mux forwards the
*active* source to ``<output>/thrust`` / ``<output>/tail_torque`` (default ``cmd/...``, the
simulator's input). As in twist_mux each source has a ``priority`` and a ``timeout``: a source
is alive while its last message is younger than its timeout, and the active source is the
selected one if alive, else the alive source of highest priority (ties: order of ``sources``),
so a controller that dies falls back to the next. Unlike twist_mux the timeout is wall time
(steady clock): in lockstep sim time stops while the simulator waits for a dead controller, so
only wall time can tell that it is dead.

Selection, live: the topic ``mux/select`` (std_msgs/String, a source name; "" = by priority),
the parameter ``select`` (settable at run time), or a schedule: ``swap_at`` (sim seconds) and
``swap_to`` switch to ``swap_to`` with the first answer to a state stamped at or after
``swap_at`` (deterministic: the step is known by the answer's tag, see
:mod:`sim_node.node`). The active source's name is published on ``mux/active`` (latched).

No step is lost or doubled by a swap: every controller answers every state; the mux keeps
each source's latest answer (tail torque and thrust: a source's tail torque is held until its
thrust comes and the two are forwarded together, tail first) and, on a switch, forwards the
new source's latest answer at once if it answers a state not yet forwarded; an answer whose
tag was already forwarded is dropped (the simulator would count it stale anyway). A state
stamped 0 starts a new run: the forwarded-tag memory, the selection and the schedule start again. The outputs are opened
only once every source's thrust topic has a publisher (``wait_for_sources``, default true).
A source is alive by its thrust messages (and, from the first answer to a state stamped 0,
for one timeout before its own first one: a slow starter is not skipped for a faster backup). Messages are
forwarded serialized, as they came (``raw=True``: no decoding on the loop's critical path).
"""

from __future__ import annotations

import sys
import time
from dataclasses import dataclass
from functools import partial
from typing import Any

from rcl_interfaces.msg import SetParametersResult
from rclpy.node import Node
from std_msgs.msg import Float64, Float64MultiArray, String

from sim_node.node import (
    DEFAULT_NAMESPACE,
    LATCHED,
    RELIABLE,
    LeanExecutor,
    Stop,
    as_bool,
    as_float,
    as_int,
    node_main,
    param,
    thrust_tag_raw,
)


@dataclass(frozen=True)
class MuxSource:
    name: str
    topic: str
    priority: int
    timeout: float  # wall seconds

    def __post_init__(self) -> None:
        if not self.name or "/" in self.name or "." in self.name:
            raise ValueError(f"source name must be a plain name, got {self.name!r}")
        if not self.topic or self.topic.endswith("/"):
            raise ValueError(f"source {self.name}: topic must be a topic prefix, got {self.topic!r}")
        if not self.timeout > 0:
            raise ValueError(f"source {self.name}: timeout must be > 0 s, got {self.timeout!r}")


@dataclass(frozen=True)
class MuxConfig:
    sources: tuple[MuxSource, ...]
    tail: bool = False
    select: str = ""
    swap_at: float = -1.0  # sim seconds; < 0: no scheduled swap
    swap_to: str = ""
    output: str = "cmd"
    wait_for_sources: bool = True

    def __post_init__(self) -> None:
        names = [s.name for s in self.sources]
        if not names:
            raise ValueError("the mux needs at least one source (parameter sources)")
        if len(set(names)) != len(names):
            raise ValueError(f"source names must be unique, got {names}")
        if self.select and self.select not in names:
            raise ValueError(f"select {self.select!r} is not a source; sources: {names}")
        if self.swap_at >= 0 and self.swap_to not in names:
            raise ValueError(f"swap_to {self.swap_to!r} is not a source; sources: {names}")

    def by_priority(self) -> list[str]:
        order = sorted(enumerate(self.sources), key=lambda item: (-item[1].priority, item[0]))
        return [s.name for _, s in order]


def config_from_parameters(node: Node) -> MuxConfig:
    """The one mapping of the mux's ROS parameters onto :class:`MuxConfig`.

    ``sources`` (names), then per source ``<name>.topic``, ``<name>.priority`` (default: the
    earlier in ``sources``, the higher), ``<name>.timeout`` (wall s, default 0.5).
    """
    names = param(node, "sources", ["pd"])
    if not isinstance(names, (list, tuple)) or not all(isinstance(n, str) for n in names):
        raise ValueError(f"parameter sources must be a list of names, got {names!r}")
    sources = []
    for i, name in enumerate(names):
        sources.append(MuxSource(
            name=name,
            topic=str(param(node, f"{name}.topic", f"controllers/{name}/cmd")),
            priority=as_int(param(node, f"{name}.priority", len(names) - i), f"{name}.priority"),
            timeout=as_float(param(node, f"{name}.timeout", 0.5), f"{name}.timeout"),
        ))
    return MuxConfig(
        sources=tuple(sources),
        tail=as_bool(param(node, "tail", False), "tail"),
        select=str(param(node, "select", "")),
        swap_at=as_float(param(node, "swap_at", -1.0), "swap_at"),
        swap_to=str(param(node, "swap_to", "")),
        output=str(param(node, "output", "cmd")),
        wait_for_sources=as_bool(param(node, "wait_for_sources", True), "wait_for_sources"),
    )


class _Source:
    def __init__(self, spec: MuxSource) -> None:
        self.spec = spec
        self.thrust: bytes | None = None  # serialized: forwarded as it came
        self.tail: bytes | None = None
        self.seen: float | None = None  # steady clock

    def alive(self, now: float) -> bool:
        return self.seen is not None and now - self.seen <= self.spec.timeout


class MuxNode(Node):
    def __init__(self) -> None:
        super().__init__("mux", namespace=DEFAULT_NAMESPACE)
        self.cfg = config_from_parameters(self)
        self.sources = {s.name: _Source(s) for s in self.cfg.sources}
        self.priority_order = self.cfg.by_priority()
        # The outputs are created once every source is matched (run()): the simulator starts only
        # when it sees a command publisher, so it never starts before the mux can hear the controllers.
        self.pub_tail: Any = None
        self.pub_thrust: Any = None
        self.pub_active = self.create_publisher(String, "mux/active", LATCHED)
        self.subs: list[Any] = []
        for name, src in self.sources.items():
            if self.cfg.tail:  # tail first: served before the thrust (sim_node.node's protocol)
                self.subs.append(self.create_subscription(
                    Float64, f"{src.spec.topic}/tail_torque", partial(self._on_tail, name), RELIABLE,
                    raw=True))
            self.subs.append(self.create_subscription(
                Float64MultiArray, f"{src.spec.topic}/thrust", partial(self._on_thrust, name), RELIABLE,
                raw=True))
        self.create_subscription(String, "mux/select", self._on_select, RELIABLE)
        self.add_on_set_parameters_callback(self._on_parameters)
        self.executor_ = LeanExecutor(self)
        self.selected = self.cfg.select
        self.swap_pending = self.cfg.swap_at >= 0
        self.swap_at_ns = round(self.cfg.swap_at * 1e9)
        self.active: str | None = None
        self.forwarded: int | None = None  # tag of the last forwarded answer
        self.forwarded_count = 0
        self.switches = 0

    # --- selection -----------------------------------------------------------------------
    def _choose(self) -> str | None:
        now = time.monotonic()
        order = ([self.selected] if self.selected else []) + self.priority_order
        for name in order:
            if self.sources[name].alive(now):
                return name
        return None

    def _update(self) -> bool:
        """Re-evaluate the active source; on a switch forward its latest answer. True if it switched."""
        new = self._choose()
        if new == self.active:
            return False
        old, self.active = self.active, new
        self.switches += 1
        self.pub_active.publish(String(data=new or ""))
        self.get_logger().info(f"active source: {old} -> {new}")
        if new is not None:
            src = self.sources[new]
            if src.thrust is not None and self._fresh(src.thrust):
                self._forward(src)
        return True

    def _select(self, name: str) -> str:
        if name and name not in self.sources:
            return f"unknown source {name!r}; sources: {list(self.sources)}"
        self.selected = name
        self._update()
        return ""

    def _on_select(self, msg: String) -> None:
        problem = self._select(msg.data.strip())
        if problem:
            self.get_logger().warning(f"mux/select: {problem}")

    def _on_parameters(self, params: list[Any]) -> SetParametersResult:
        for p in params:
            if p.name == "select":
                value = p.value if isinstance(p.value, str) else ""
                if value and value not in self.sources:
                    return SetParametersResult(successful=False, reason=f"unknown source {value!r}")
                self.selected = value
            elif p.name in ("sources", "tail", "output") or "." in p.name:
                return SetParametersResult(successful=False, reason=f"{p.name} is fixed at start-up")
        return SetParametersResult(successful=True)

    # --- forwarding ----------------------------------------------------------------------
    def _fresh(self, msg: bytes) -> bool:
        tag = thrust_tag_raw(msg)
        return tag is None or self.forwarded is None or tag > self.forwarded

    def _forward(self, src: _Source) -> None:
        """Forward a source's latest answer: its tail torque, then its thrust (one pair, in that order)."""
        msg = src.thrust
        if self.pub_thrust is None or msg is None:
            return
        tag = thrust_tag_raw(msg)
        if tag is not None and self.forwarded is not None and tag <= self.forwarded:
            return
        if self.pub_tail is not None and src.tail is not None:
            self.pub_tail.publish(src.tail)
        self.pub_thrust.publish(msg)
        self.forwarded_count += 1
        if tag is not None:
            self.forwarded = tag

    def _on_tail(self, name: str, msg: bytes) -> None:
        # Held until the thrust that follows it: the pair is forwarded together (_forward).
        self.sources[name].tail = msg

    def _on_thrust(self, name: str, msg: bytes) -> None:
        src = self.sources[name]
        src.thrust = msg
        src.seen = time.monotonic()
        tag = thrust_tag_raw(msg)
        if tag == 0 and self.forwarded != 0:  # the first answer of a new run (sim start or reset)
            self.forwarded = None
            # Every source is alive for one timeout from here, answer or not: the first answer of
            # a lower-priority source must not win the first step over a slower selected one.
            for other in self.sources.values():
                other.seen = src.seen
            if self.swap_pending or self.cfg.swap_at >= 0:
                self.swap_pending = self.cfg.swap_at >= 0
                self.selected = self.cfg.select
        if self.swap_pending and tag is not None and tag >= self.swap_at_ns:
            self.swap_pending = False
            self.get_logger().info(f"scheduled swap at t={tag / 1e9:.3f} s to {self.cfg.swap_to}")
            self.selected = self.cfg.swap_to
        if not self._update() and self.active == name:
            self._forward(src)

    # --- loop ----------------------------------------------------------------------------
    def _open_outputs(self) -> None:
        out = self.cfg.output
        if self.cfg.tail:
            self.pub_tail = self.create_publisher(Float64, f"{out}/tail_torque", RELIABLE)
        self.pub_thrust = self.create_publisher(Float64MultiArray, f"{out}/thrust", RELIABLE)

    def run(self) -> int:
        spin = self.executor_.spin_once
        if self.cfg.wait_for_sources:
            last_log = time.monotonic()
            while not Stop.requested and not all(s.get_publisher_count() >= 1 for s in self.subs):
                spin(0.02)
                if time.monotonic() - last_log > 5.0:
                    last_log = time.monotonic()
                    missing = [s.topic_name for s in self.subs if s.get_publisher_count() < 1]
                    self.get_logger().info(f"waiting for source publishers on {missing}")
        self._open_outputs()
        while not Stop.requested:
            spin(0.01)
            self._update()  # a source that went silent falls back to the next
        return 0

    def close(self) -> None:
        pass


def main(args: list[str] | None = None) -> int:
    """Entry point of the command mux (``birotor node mux``, ros_pkgs' executable)."""
    return node_main(MuxNode, args, "command mux")


if __name__ == "__main__":
    sys.exit(main())
