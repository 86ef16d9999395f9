"""nis_slam_msgs over real DDS between two OS processes, the Fast DDS profile, and the
ROS-free core.

The DDS test starts two subprocesses (tests/ros/dds_peer.py, real rclpy on rmw_fastrtps_cpp
with the shipped profile, a domain id and topic prefix unique to this run): the driver sends a
sample of every message type -- an 8 MiB MapUpdate and 640x480 Keyframes among them -- the
echo process checks every field against its own copy of the samples and sends each message
back, and the driver checks the echo. The services are called once each. This test process
itself never imports rclpy.
"""

from __future__ import annotations

import ast
import json
import os
import subprocess
import sys
import time
import xml.etree.ElementTree as ET
from pathlib import Path

import pytest

from nis_slam_ros import dds

HERE = Path(__file__).resolve().parent
REPO = HERE.parents[1]
PEER = HERE / "dds_peer.py"

#: Every message type msg_defs/msg defines; the DDS test must exchange each of them.
EXPECTED_TYPES = {"Keyframe", "KeyframePoses", "MapUpdate", "Segmentation", "SemanticMesh"}
SERVICES = {"save_map", "load_map", "reset", "render_view"}

DRIVER_TIMEOUT_S = 40.0
MIB = 1 << 20

NS = "{http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles}"

#: Top-level modules of the ROS runtime that nis_slam_core must never import.
ROS_MODULES = {
    "rclpy", "rcl_interfaces", "rosidl_runtime_py", "rosidl_parser", "ament_index_python",
    "launch", "launch_ros", "builtin_interfaces", "std_msgs", "std_srvs", "sensor_msgs",
    "geometry_msgs", "nav_msgs", "visualization_msgs", "nis_slam_msgs", "nis_slam_ros",
}


def _run_peers(tmp_path: Path) -> tuple[dict, dict, str]:
    """Run echo + driver to completion; returns (driver report, echo report, both stderrs)."""
    domain_id = 1 + os.getpid() % 100
    prefix = f"/nis_slam_test_{os.getpid()}_{time.monotonic_ns()}"
    env = dds.dds_environ(domain_id=domain_id)
    common = ["--seed", "20240611", "--prefix", prefix]
    procs = {}
    files = {}
    try:
        for role, timeout in (("echo", DRIVER_TIMEOUT_S + 10), ("driver", DRIVER_TIMEOUT_S)):
            out = (tmp_path / f"{role}.out").open("w+")
            err = (tmp_path / f"{role}.err").open("w+")
            files[role] = (out, err)
            procs[role] = subprocess.Popen(
                [sys.executable, str(PEER), role, *common, "--timeout", str(timeout)],
                cwd=HERE, env=env, stdin=subprocess.DEVNULL, stdout=out, stderr=err)
        procs["driver"].wait(timeout=DRIVER_TIMEOUT_S + 15)
        procs["echo"].wait(timeout=15)
    finally:
        for proc in procs.values():
            if proc.poll() is None:
                proc.kill()
                proc.wait(timeout=10)
    reports, stderr = {}, ""
    for role, (out, err) in files.items():
        out.seek(0)
        err.seek(0)
        text, errors = out.read(), err.read()
        out.close()
        err.close()
        stderr += f"--- {role} (exit {procs[role].returncode}) ---\n{errors}"
        lines = text.strip().splitlines()
        assert lines, f"{role} printed no report\n{stderr}"
        reports[role] = json.loads(lines[-1])
    for role, proc in procs.items():
        assert proc.returncode == 0, f"{role} failed: {json.dumps(reports[role])}\n{stderr}"
    return reports["driver"], reports["echo"], stderr


def test_two_processes_exchange_every_message_type(tmp_path):
    driver, echo, stderr = _run_peers(tmp_path)

    defined = {p.stem for p in (REPO / "msg_defs" / "msg").glob("*.msg")}
    assert defined == EXPECTED_TYPES
    sent_types = {s["type"] for s in driver["samples"].values()}
    assert sent_types == EXPECTED_TYPES

    for name, sample in driver["samples"].items():
        assert sample["mismatches"] == [], name
        assert sample["round_trips"] >= 1, name
    assert driver["ok"] is True

    # The echo side received each sample (the map update once per round trip) and found
    # every field equal to what was sent.
    assert echo["mismatches"] == {}
    assert set(echo["received"]) == set(driver["samples"])
    assert echo["received"]["map_update"] == driver["samples"]["map_update"]["round_trips"]
    assert echo["ok"] is True

    big = driver["samples"]["map_update"]
    assert big["payload_bytes"] >= 8 * MIB
    assert big["round_trips"] >= 3
    keyframe = driver["samples"]["keyframe"]
    assert keyframe["color_size"] == [640, 480]
    assert keyframe["payload_bytes"] >= 640 * 480 * (3 + 4)

    assert set(driver["services"]) == SERVICES
    assert all(diffs == [] for diffs in driver["services"].values()), driver["services"]
    assert sorted(echo["service_calls"]) == sorted(SERVICES)

    # Both processes ran Fast DDS with the shipped profile: its 64 MiB shared-memory segment
    # is mapped (the default segment is 512 KiB) and the XML parser reported nothing.
    for report in (driver, echo):
        environment = report["environment"]
        assert environment["rmw"] == "rmw_fastrtps_cpp"
        assert environment["profile"] == str(dds.PROFILE_PATH)
        assert environment["shm_segment_bytes"] >= 64 * MIB
    assert "XMLPARSER" not in stderr, stderr

    print(json.dumps({
        "map_update_bytes": big["payload_bytes"],
        "map_update_rtt_median_ms": round(big["rtt_median_s"] * 1e3, 2),
        "map_update_rtt_min_ms": round(big["rtt_min_s"] * 1e3, 2),
        "keyframe_rtt_ms": round(keyframe["rtt_median_s"] * 1e3, 2),
        "discovery_s": round(driver["discovery_s"], 3),
    }))


def test_dds_environ_sets_rmw_profile_and_domain():
    env = dds.dds_environ({"PATH": "/usr/bin"}, domain_id=42)
    assert env["PATH"] == "/usr/bin"
    assert env["RMW_IMPLEMENTATION"] == "rmw_fastrtps_cpp"
    assert env["FASTRTPS_DEFAULT_PROFILES_FILE"] == str(dds.PROFILE_PATH)
    assert env["FASTDDS_DEFAULT_PROFILES_FILE"] == str(dds.PROFILE_PATH)
    assert env["ROS_DOMAIN_ID"] == "42"
    assert env["ROS_AUTOMATIC_DISCOVERY_RANGE"] == "LOCALHOST"
    assert dds.dds_environ({"ROS_AUTOMATIC_DISCOVERY_RANGE": "SUBNET"})[
        "ROS_AUTOMATIC_DISCOVERY_RANGE"] == "SUBNET"
    assert "ROS_DOMAIN_ID" not in dds.dds_environ({})


@pytest.mark.parametrize("bad", [-1, 233, True, "7"])
def test_dds_environ_rejects_bad_domain_ids(bad):
    with pytest.raises((ValueError, TypeError)):
        dds.dds_environ({}, domain_id=bad)


def test_dds_environ_rejects_missing_profile(tmp_path):
    with pytest.raises(FileNotFoundError):
        dds.dds_environ({}, profile=tmp_path / "missing.xml")


def test_profile_is_large_shm_plus_loopback_udp():
    root = ET.parse(dds.profile_path()).getroot()
    descriptors = {d.findtext(f"{NS}transport_id"): d
                   for d in root.iter(f"{NS}transport_descriptor")}
    kinds = {tid: d.findtext(f"{NS}type") for tid, d in descriptors.items()}
    assert sorted(kinds.values()) == ["SHM", "UDPv4"]
    shm = next(d for d in descriptors.values() if d.findtext(f"{NS}type") == "SHM")
    assert int(shm.findtext(f"{NS}segment_size")) >= 64 * MIB
    udp = next(d for d in descriptors.values() if d.findtext(f"{NS}type") == "UDPv4")
    assert [a.text for a in udp.iter(f"{NS}address")] == ["127.0.0.1"]

    participants = root.findall(f"{NS}participant")
    assert len(participants) == 1
    participant = participants[0]
    assert participant.get("is_default_profile") == "true"
    rtps = participant.find(f"{NS}rtps")
    assert rtps.findtext(f"{NS}useBuiltinTransports") == "false"
    used = [t.text for t in rtps.find(f"{NS}userTransports")]
    assert sorted(used) == sorted(descriptors)


def _imported_modules(source: str) -> set[str]:
    """Top-level module names imported by `source`, including importlib/__import__ strings."""
    names = set()
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            names.update(alias.name.split(".")[0] for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.add(node.module.split(".")[0])
        elif (isinstance(node, ast.Call) and node.args
              and isinstance(node.args[0], ast.Constant) and isinstance(node.args[0].value, str)
              and ast.unparse(node.func) in {"__import__", "importlib.import_module",
                                             "import_module"}):
            names.add(node.args[0].value.split(".")[0])
    return names


def test_import_scanner_sees_every_import_form():
    source = ("import os, rclpy.node\nfrom std_msgs.msg import Header\nfrom . import x\n"
              "importlib.import_module('nis_slam_msgs.msg')\n__import__('launch')\n")
    assert _imported_modules(source) == {"os", "rclpy", "std_msgs", "nis_slam_msgs", "launch"}


def test_core_never_imports_ros():
    sources = sorted((REPO / "nis_slam_core").rglob("*.py"))
    assert sources, "no nis_slam_core sources found"
    offenders = {}
    for path in sources:
        ros = {m for m in _imported_modules(path.read_text()) if m in ROS_MODULES
               or m.startswith(("rcl", "rmw", "rosidl"))}
        if ros:
            offenders[str(path.relative_to(REPO))] = sorted(ros)
    assert offenders == {}


def test_core_imports_with_an_empty_environment():
    code = ("import sys, nis_slam_core\n"
            "assert 'rclpy' not in sys.modules, 'nis_slam_core pulled in rclpy'\n"
            "print(nis_slam_core.__file__)\n")
    result = subprocess.run([sys.executable, "-c", code], cwd=REPO, env={},
                            stdin=subprocess.DEVNULL, capture_output=True, text=True,
                            timeout=60)
    assert result.returncode == 0, result.stderr
    assert Path(result.stdout.strip()).resolve() == REPO / "nis_slam_core" / "__init__.py"


def test_messages_import_with_an_empty_environment():
    """The build contract: nothing sourced, no variables, typesupport libraries found."""
    code = ("import rclpy, nis_slam_msgs.msg, nis_slam_msgs.srv\n"
            "from rclpy.type_support import check_for_type_support\n"
            "for name in ('Keyframe', 'KeyframePoses', 'MapUpdate', 'Segmentation',"
            " 'SemanticMesh'):\n"
            "    check_for_type_support(getattr(nis_slam_msgs.msg, name))\n"
            "for name in ('LoadMap', 'RenderView', 'Reset', 'SaveMap'):\n"
            "    check_for_type_support(getattr(nis_slam_msgs.srv, name))\n"
            "print(nis_slam_msgs.msg.__file__)\n")
    result = subprocess.run([sys.executable, "-c", code], cwd="/", env={},
                            stdin=subprocess.DEVNULL, capture_output=True, text=True,
                            timeout=60)
    assert result.returncode == 0, result.stderr
    assert Path(result.stdout.strip()).is_relative_to(REPO / "install")


def test_env_sh_matches_dds_environ():
    result = subprocess.run(
        ["bash", "-c", "source scripts/env.sh && source scripts/env.sh && env -0"],
        cwd=REPO, env={"PATH": "/usr/bin:/bin"}, stdin=subprocess.DEVNULL,
        capture_output=True, timeout=30)
    assert result.returncode == 0, result.stderr.decode()
    shell = dict(item.split("=", 1) for item in result.stdout.decode().split("\0") if item)
    expected = dds.dds_environ({})
    for name in ("RMW_IMPLEMENTATION", "FASTRTPS_DEFAULT_PROFILES_FILE",
                 "FASTDDS_DEFAULT_PROFILES_FILE", "ROS_AUTOMATIC_DISCOVERY_RANGE"):
        assert shell[name] == expected[name], name
    assert shell["AMENT_PREFIX_PATH"].split(":") == [str(REPO / "install"), str(REPO / ".venv")]
    library_path = shell["LD_LIBRARY_PATH"].split(":")
    assert str(REPO / "install" / "lib") in library_path
    assert len(library_path) == len(set(library_path))  # sourcing twice added nothing


def test_apply_dds_environment_in_process_before_rclpy_init():
    """The way a node uses it: apply in-process, then rclpy.init(); Fast DDS takes the profile."""
    code = f"""
import os, sys
sys.path.insert(0, {str(REPO)!r})
from nis_slam_ros import dds
dds.apply_dds_environment(domain_id={1 + (os.getpid() + 50) % 100})
import rclpy
rclpy.init()
node = rclpy.create_node('nis_slam_dds_apply_test')
segments = [line.split() for line in open('/proc/self/maps')]
largest = max((int(f[0].split('-')[1], 16) - int(f[0].split('-')[0], 16)
               for f in segments if len(f) >= 6 and f[5].startswith('/dev/shm/fastrtps_')),
              default=0)
try:
    dds.apply_dds_environment()
    raised = False
except RuntimeError:
    raised = True
node.destroy_node()
rclpy.shutdown()
print(os.environ['RMW_IMPLEMENTATION'], os.environ['FASTRTPS_DEFAULT_PROFILES_FILE'], largest,
      raised)
"""
    result = subprocess.run([sys.executable, "-c", code], cwd="/",
                            env={"HOME": os.environ.get("HOME", "/root")},
                            stdin=subprocess.DEVNULL, capture_output=True, text=True,
                            timeout=60)
    assert result.returncode == 0, result.stderr
    rmw, profile, segment, raised = result.stdout.split()
    assert rmw == "rmw_fastrtps_cpp"
    assert profile == str(dds.PROFILE_PATH)
    assert int(segment) >= 64 * MIB
    assert raised == "True"
