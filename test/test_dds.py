"""Loopback-only DDS: the shipped profile, the harness settings, and real traffic through them."""

import os
import xml.etree.ElementTree as ET

import pytest

from rgbd_pose.resources import DDS_PROFILE, apply_loopback_dds, config_file, pick_domain_id

NS = {"f": "http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles"}


def test_harness_put_this_run_on_loopback():
    assert os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] == "LOCALHOST"
    assert os.environ["FASTRTPS_DEFAULT_PROFILES_FILE"] == str(config_file(DDS_PROFILE))
    assert 1 <= int(os.environ["ROS_DOMAIN_ID"]) <= 100


def test_inherited_domain_id_is_not_reused():
    ours = pick_domain_id()
    inherited = str(ours % 100 + 1)  # another valid id, e.g. a robot's
    env = {"ROS_DOMAIN_ID": inherited}
    apply_loopback_dds(env=env)
    assert env["ROS_DOMAIN_ID"] == str(ours) != inherited
    apply_loopback_dds(domain_id=7, env=env)
    assert env["ROS_DOMAIN_ID"] == "7"
    assert {pick_domain_id(s) for s in range(1000)} == set(range(1, 101))


def test_profile_is_shared_memory_plus_udp_on_127_0_0_1_only():
    root = ET.parse(config_file(DDS_PROFILE)).getroot()
    transports = {t.find("f:transport_id", NS).text: t for t in root.iterfind(".//f:transport_descriptor", NS)}
    kinds = {tid: t.find("f:type", NS).text for tid, t in transports.items()}
    assert sorted(kinds.values()) == ["SHM", "UDPv4"]
    shm = next(t for t in transports.values() if t.find("f:type", NS).text == "SHM")
    assert int(shm.find("f:segment_size", NS).text) == 16 * 1024 * 1024
    assert int(shm.find("f:port_queue_capacity", NS).text) == 1024
    udp = next(t for t in transports.values() if t.find("f:type", NS).text == "UDPv4")
    assert [a.text for a in udp.iterfind("f:interfaceWhiteList/f:address", NS)] == ["127.0.0.1"]

    participant = root.find("f:participant", NS)
    assert participant.get("is_default_profile") == "true"
    rtps = participant.find("f:rtps", NS)
    assert rtps.find("f:useBuiltinTransports", NS).text == "false"
    assert sorted(t.text for t in rtps.iterfind("f:userTransports/f:transport_id", NS)) == sorted(transports)


@pytest.mark.slow
def test_rgbd_frames_cross_processes_at_30hz():
    """640x480 rgb8 + 16UC1 + CameraInfo at 30 Hz, best effort, from a child process.

    Stock transports deliver ~60% of image frames best effort (docs/dds.md); the
    loopback profile delivers them all, so most must arrive here.
    """
    from rgbd_pose.dds_probe import TOPICS, measure

    result = measure(frames=45, rate_hz=30.0)
    assert result.rgb_ratio >= 0.8, result
    assert result.received[TOPICS[1]] >= 0.8 * 45 and result.received[TOPICS[2]] >= 0.8 * 45
    assert result.latency_ms_p50 is not None and result.latency_ms_p50 < 100
