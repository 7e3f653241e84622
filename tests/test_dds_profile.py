"""The Fast DDS profile the graph's processes start with (birotor/config/fastdds_profile.xml).

Fast DDS reports a profile it cannot parse in its log (stdout) and carries on with its defaults, so a typo
would silently undo the profile: these tests parse it as Fast DDS does, in a real participant, and
check that a broken copy is reported (the check is sensitive), and that :func:`graph_env` points
at it unless the user named a profiles file.
"""

from __future__ import annotations

import subprocess
import sys
import xml.etree.ElementTree as ET
from pathlib import Path

import pytest

from birotor.graph import DDS_PROFILE, dds_env, free_domain_id, graph_env

NS = {"f": "http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles"}

# A participant with one publisher: Fast DDS loads the default profiles file when the first
# participant is created and builds the writer from its default data_writer profile.
PROBE = """
import rclpy
from std_msgs.msg import Float64
rclpy.init()
node = rclpy.create_node("profile_probe")
node.create_publisher(Float64, "probe", 10)
node.destroy_node()
rclpy.try_shutdown()
print("probe done")
"""


def _duration_s(element: ET.Element) -> float:
    return int(element.findtext("f:sec", "0", NS)) + int(element.findtext("f:nanosec", "0", NS)) * 1e-9


def test_profile_sets_the_writer_timings_as_its_comment_says() -> None:
    root = ET.parse(DDS_PROFILE).getroot()
    writers = root.findall("f:profiles/f:data_writer", NS)
    assert len(writers) == 1 and writers[0].get("is_default_profile") == "true"
    times = writers[0].find("f:times", NS)
    assert times is not None
    assert [child.tag.split("}")[1] for child in times] == ["heartbeatPeriod", "nackSupressionDuration"]
    assert _duration_s(times.find("f:nackSupressionDuration", NS)) == pytest.approx(0.05)
    assert _duration_s(times.find("f:heartbeatPeriod", NS)) == pytest.approx(0.1)
    # Nothing else: every other QoS stays rmw_fastrtps's and the ROS QoS the nodes ask for.
    assert [child.tag.split("}")[1] for child in root.find("f:profiles", NS)] == ["data_writer"]


def _probe(profile: Path) -> subprocess.CompletedProcess:
    env = graph_env(free_domain_id())
    env["FASTRTPS_DEFAULT_PROFILES_FILE"] = str(profile)
    return subprocess.run([sys.executable, "-c", PROBE], env=env, capture_output=True, text=True, timeout=60)


def test_fast_dds_loads_the_profile_without_complaint(tmp_path: Path) -> None:
    good = _probe(DDS_PROFILE)
    out = good.stdout + good.stderr  # Fast DDS logs to stdout
    assert good.returncode == 0 and "probe done" in out, out
    assert "XMLPARSER" not in out and "Error" not in out, out
    # The same check on a copy with one misspelt element: Fast DDS says so on stderr.
    broken = tmp_path / "broken.xml"
    broken.write_text(DDS_PROFILE.read_text().replace("<nanosec>50000000</nanosec>", "<nanosecs>5</nanosecs>"))
    bad = _probe(broken)
    out = bad.stdout + bad.stderr
    assert bad.returncode == 0 and "XMLPARSER" in out and "broken.xml" in out, out


def test_graph_env_uses_the_profile_unless_the_user_names_one() -> None:
    assert graph_env(12, base={})["FASTRTPS_DEFAULT_PROFILES_FILE"] == str(DDS_PROFILE)
    assert DDS_PROFILE.is_file()
    own = {"FASTRTPS_DEFAULT_PROFILES_FILE": "/etc/mine.xml"}
    assert graph_env(12, base=own)["FASTRTPS_DEFAULT_PROFILES_FILE"] == "/etc/mine.xml"
    env = graph_env(12, base={"FASTDDS_DEFAULT_PROFILES_FILE": "/etc/mine3.xml"})
    assert "FASTRTPS_DEFAULT_PROFILES_FILE" not in env and env["FASTDDS_DEFAULT_PROFILES_FILE"] == "/etc/mine3.xml"


def test_dds_env_is_what_the_launch_files_add() -> None:
    """birotor_bringup's launch description sets exactly dds_env(os.environ) (SetEnvironmentVariable)."""
    assert dds_env({}) == {"RMW_FASTRTPS_PUBLICATION_MODE": "SYNCHRONOUS",
                           "FASTRTPS_DEFAULT_PROFILES_FILE": str(DDS_PROFILE)}
    assert dds_env({"RMW_FASTRTPS_PUBLICATION_MODE": "ASYNCHRONOUS", "FASTRTPS_DEFAULT_PROFILES_FILE": "/x.xml"}) == {}
    assert dds_env({"FASTRTPS_DEFAULT_PROFILES_FILE": ""}) == dds_env({})  # empty: not a file named
