"""Determinism and exposure of ``birotor fly`` (real processes).

Two lockstep flights with the same seed record the same messages: every topic byte for byte
(so the decoded messages are equal too), and ``/diagnostics`` equal once its wall-clock values
(wall time, rates, latency, jitter, memory) are set aside. While they fly, the environment of
every spawned node is read from /proc: the first flight with the defaults (discovery on this
host only, on a free random domain of its own), the second with ``--network --domain-id N``
(discovery open to the subnet, on N): what it records must not change either.
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any

import pytest

from birotor.commands import fly as fly_cmd
from birotor.graph import DDS_PROFILE, free_domain_id, graph_env
from runlog.reader import read_run

pytestmark = [pytest.mark.ros, pytest.mark.timeout(150)]
DURATION = 1.0
# wall-clock values of the sim's status: the rest of it must repeat exactly
WALL_KEYS = {"wall_time", "steps_per_second", "latency_p50_ms", "latency_p99_ms", "jitter_p50_ms", "jitter_p99_ms",
             "rss_mb"}
NODES = {"pd", "mux", "recorder", "sim"}


@dataclass(frozen=True)
class _PatientPlan(fly_cmd.FlyPlan):
    """birotor fly's plan with a longer start-up settle: on this loaded machine the mux may see the
    sim's command subscription later than fly's 0.5 s, and step 0 would go unanswered (a late step
    on cut motors, not the same flight twice). See docs/reliability.md."""

    def sim_params(self) -> dict[str, Any]:
        return {**super().sim_params(), "settle_time": 1.5, "lockstep_timeout": 10.0}  # (no late step: load)


class _Environments:
    """``monitor`` of :func:`fly`: the environment of every node process, read once from /proc."""

    def __init__(self) -> None:
        self.env: dict[str, dict[str, str]] = {}

    def __call__(self, graph: Any) -> None:
        for name, proc in graph.procs.items():
            if name not in self.env:
                try:
                    raw = Path(f"/proc/{proc.pid}/environ").read_bytes()
                except OSError:
                    continue
                self.env[name] = dict(e.split("=", 1) for e in raw.decode().split("\0") if "=" in e)


def _flight(tmp: Path, name: str, *argv: str) -> tuple[Any, _Environments]:
    parser = argparse.ArgumentParser()
    fly_cmd.configure(parser)
    args = parser.parse_args(["--duration", str(DURATION), "--start", "1.5", "-1.0", "--out", str(tmp / f"{name}.mcap"),
                              *argv])
    plan = fly_cmd.plan_from_args(args)
    plan = _PatientPlan(**{f.name: getattr(plan, f.name) for f in fields(plan)})
    envs = _Environments()
    return fly_cmd.fly(plan, tmp / f"logs_{name}", monitor=envs), envs


def _messages(path: Path) -> dict[str, list[Any]]:
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    out: dict[str, list[Any]] = {}
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        for _schema, channel, message, msg in reader.iter_decoded_messages(log_time_order=False):
            if channel.topic == "/diagnostics":
                item: Any = (message.log_time, [
                    (s.level, s.name, s.hardware_id, {kv.key: kv.value for kv in s.values if kv.key not in WALL_KEYS})
                    for s in msg.status])
            else:
                item = (message.log_time, message.publish_time, bytes(message.data))
            out.setdefault(channel.topic, []).append(item)
    # the sim's and the mux's statuses of one step may arrive in either order: compare them by time, then name
    out["/diagnostics"] = sorted(out.get("/diagnostics", []), key=lambda d: (d[0], [s[1] for s in d[1]]))
    return out


@pytest.fixture(scope="module")
def two_flights(tmp_path_factory: pytest.TempPathFactory) -> list[tuple[Any, _Environments]]:
    tmp = tmp_path_factory.mktemp("determinism")
    domain = free_domain_id()
    return [_flight(tmp, "first", "--seed", "7"),
            _flight(tmp, "second", "--seed", "7", "--network", "--domain-id", str(domain))]


def test_two_lockstep_runs_with_the_same_seed_record_the_same_messages(two_flights: list) -> None:
    (a, _), (b, _) = two_flights
    ma, mb = _messages(a.out), _messages(b.out)
    assert set(ma) == set(mb) and "/birotor/state" in ma
    for topic in ma:
        assert len(ma[topic]) == len(mb[topic]), topic
        assert ma[topic] == mb[topic], topic
    assert len(ma["/birotor/state"]) == round(DURATION / 0.01) + 1
    ra, rb = read_run(a.out), read_run(b.out)
    assert not ra.problems and not rb.problems
    assert ra.metadata["seed"] == rb.metadata["seed"] == 7
    differ = {k for k in ra.metadata if ra.metadata[k] != rb.metadata.get(k)}
    assert differ <= {"created_utc"}, differ  # the description of the run is the same too
    assert ma["/diagnostics"][-1][1][0][3]["late_steps"] == "0"


def test_fly_discovers_on_localhost_and_its_own_domain_unless_told(two_flights: list) -> None:
    (first, envs), (second, envs_net) = two_flights
    assert set(envs.env) == set(envs_net.env) == NODES
    for env in envs.env.values():
        assert env["ROS_AUTOMATIC_DISCOVERY_RANGE"] == "LOCALHOST"
        assert env["ROS_DOMAIN_ID"] == str(first.domain_id)
        assert env["FASTRTPS_DEFAULT_PROFILES_FILE"] == str(DDS_PROFILE)  # tests/test_dds_profile.py
    assert 1 <= first.domain_id <= 101
    for env in envs_net.env.values():  # --network --domain-id N
        assert env["ROS_AUTOMATIC_DISCOVERY_RANGE"] == "SUBNET"
        assert env["ROS_DOMAIN_ID"] == str(second.domain_id)


def test_graph_env_defaults() -> None:
    env = graph_env(12, base={"ROS_AUTOMATIC_DISCOVERY_RANGE": "SUBNET", "ROS_DOMAIN_ID": "0"})
    assert env["ROS_AUTOMATIC_DISCOVERY_RANGE"] == "LOCALHOST" and env["ROS_DOMAIN_ID"] == "12"
    assert graph_env(12, network=True, base={})["ROS_AUTOMATIC_DISCOVERY_RANGE"] == "SUBNET"
    with pytest.raises(ValueError, match="ROS_DOMAIN_ID"):
        graph_env(300)


def test_rotor_thrust_carries_its_step(two_flights: list) -> None:
    from mcap.reader import make_reader

    from sim_node.protocol import thrust_tag_raw

    with open(two_flights[0][0].out, "rb") as f:
        for _schema, _channel, message in make_reader(f).iter_messages(topics=["/birotor/rotor_thrust"]):
            assert thrust_tag_raw(message.data) == message.log_time


def test_a_rollout_writes_the_messages_the_graph_recorded(two_flights: list, tmp_path: Path) -> None:
    """runlog.rollout: the same topics and bytes as the ROS graph records (its commands tagged as the
    controllers' answers are), for the same controller and start; /diagnostics aside (wall-time figures)."""
    from birotor.cli import main

    (flight, _), _ = two_flights
    out = tmp_path / "rollout.mcap"
    assert main(["rollout", "--controller", "pd", "--start", "1.5", "-1.0", "--duration", str(DURATION),
                 "--seed", "7", "--out", str(out)]) == 0
    graph, rollout = _messages(flight.out), _messages(out)
    assert set(rollout) == set(graph)
    # The graph's controller also answers the last state, which nothing flies; a rollout has no such command.
    assert len(graph["/birotor/cmd/thrust"]) == len(rollout["/birotor/cmd/thrust"]) + 1
    graph["/birotor/cmd/thrust"].pop()
    for topic in set(rollout) - {"/diagnostics"}:  # the reports: the sim's and the mux's wall-time figures
        assert len(rollout[topic]) == len(graph[topic]), topic
        times = [(t, p) for t, p, _ in graph[topic]]
        assert [(t, p) for t, p, _ in rollout[topic]] == times, topic
        same = sum(a[2] == b[2] for a, b in zip(rollout[topic], graph[topic], strict=True))
        assert same == len(graph[topic]), (topic, same, len(graph[topic]))


def test_a_domain_chosen_moments_ago_by_another_process_is_not_chosen_again(tmp_path: Path,
                                                                             monkeypatch: pytest.MonkeyPatch) -> None:
    """Between free_domain_id's port check and its nodes binding their ports a graph's domain looks free:
    a claim (a file per domain, DOMAIN_CLAIM_S) keeps a second run on this host from taking it meanwhile;
    an expired claim is taken over, and with every free domain claimed the ports decide alone."""
    import os
    import random
    import time

    from birotor import graph

    monkeypatch.setattr(graph, "DOMAIN_CLAIMS", tmp_path / "claims")
    monkeypatch.setattr(graph, "domain_ports_free", lambda d, participants=6: d in (5, 9))
    first = graph.free_domain_id(random.Random(1))
    second = graph.free_domain_id(random.Random(1))  # the same shuffle: without the claim, the same domain
    assert {first, second} == {5, 9}
    again = graph.free_domain_id(random.Random(1))  # both claimed: the ports alone decide
    assert again in (5, 9)
    old = time.time() - graph.DOMAIN_CLAIM_S - 1
    os.utime(tmp_path / "claims" / str(first), (old, old))  # expired
    assert graph.claim_domain(first, tmp_path / "claims") and not graph.claim_domain(first, tmp_path / "claims")
