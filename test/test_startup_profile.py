"""``run_node`` gives Fast DDS the package's fast-discovery profile unless the user configured Fast DDS."""
from __future__ import annotations

import os

import pytest

import conftest
from fastadapt_ros import ros_interface as ri

NAMES = ("FASTRTPS_DEFAULT_PROFILES_FILE", "FASTDDS_DEFAULT_PROFILES_FILE")
SOURCE_PROFILE = str(conftest.ROOT / "config" / "fastdds_fast_discovery.xml")


@pytest.fixture(autouse=True)
def not_installed(monkeypatch, tmp_path):
    """No sourced workspace, and a working directory without a Fast DDS profiles file."""
    monkeypatch.delenv("AMENT_PREFIX_PATH", raising=False)
    monkeypatch.chdir(tmp_path)


@pytest.mark.parametrize("rmw", [None, "", "rmw_fastrtps_cpp", "rmw_fastrtps_dynamic_cpp"])
def test_fast_dds_without_a_profile_gets_the_source_trees_profile(rmw):
    environ = {} if rmw is None else {"RMW_IMPLEMENTATION": rmw}
    assert ri.use_fast_discovery_profile(environ) == SOURCE_PROFILE
    assert {name: environ[name] for name in NAMES} == dict.fromkeys(NAMES, SOURCE_PROFILE)


def test_an_installed_package_uses_the_profile_in_its_share_folder(monkeypatch, tmp_path):
    prefix = tmp_path / "install"
    (prefix / "share" / "ament_index" / "resource_index" / "packages").mkdir(parents=True)
    (prefix / "share" / "ament_index" / "resource_index" / "packages" / "fastadapt_ros").touch()
    (prefix / "share" / "fastadapt_ros" / "config").mkdir(parents=True)
    installed = prefix / "share" / "fastadapt_ros" / "config" / "fastdds_fast_discovery.xml"
    installed.write_text("<dds/>")
    monkeypatch.setenv("AMENT_PREFIX_PATH", str(prefix))
    environ = {}
    assert ri.use_fast_discovery_profile(environ) == str(installed)
    assert environ == dict.fromkeys(NAMES, str(installed))


@pytest.mark.parametrize("environ", [
    {"FASTRTPS_DEFAULT_PROFILES_FILE": "/etc/mine.xml"},
    {"FASTDDS_DEFAULT_PROFILES_FILE": "/etc/mine.xml"},
    {"FASTRTPS_DEFAULT_PROFILES_FILE": ""},  # set, if empty: still the user's choice
    {"RMW_IMPLEMENTATION": "rmw_cyclonedds_cpp"},
    {"RMW_IMPLEMENTATION": "rmw_zenoh_cpp", "FASTRTPS_DEFAULT_PROFILES_FILE": "/etc/mine.xml"},
], ids=["fastrtps-variable", "fastdds-variable", "empty-variable", "cyclonedds", "zenoh"])
def test_a_users_setting_or_another_rmw_is_left_alone(environ):
    before = dict(environ)
    assert ri.use_fast_discovery_profile(environ) is None
    assert environ == before


@pytest.mark.parametrize("name", ["DEFAULT_FASTRTPS_PROFILES.xml", "DEFAULT_FASTDDS_PROFILES.xml"])
def test_a_profiles_file_in_the_working_directory_is_left_to_fast_dds(tmp_path, name):
    (tmp_path / name).write_text("<dds/>")  # Fast DDS loads it by itself
    environ = {}
    assert ri.use_fast_discovery_profile(environ) is None
    assert environ == {}


@pytest.fixture
def init_sees(monkeypatch):
    """What rclpy.init would see of the profile variables: the fake init records them, then
    refuses to start, so run_node ends at once (exit 1) without any participant."""
    for name in NAMES:
        monkeypatch.delenv(name, raising=False)  # restored after the test
    seen = {}

    def init(*args, **kwargs):
        seen.update({name: os.environ.get(name) for name in NAMES})
        raise ValueError("stop here")

    monkeypatch.setattr(ri.rclpy, "init", init)
    return seen


def test_run_node_sets_the_profile_before_rclpy_init(init_sees):
    with pytest.raises(SystemExit) as stopped:
        ri.run_node(lambda: pytest.fail("no node without rclpy.init"))
    assert stopped.value.code == 1
    assert init_sees == dict.fromkeys(NAMES, SOURCE_PROFILE)


def test_run_node_keeps_the_users_profile(init_sees, monkeypatch):
    monkeypatch.setenv("FASTRTPS_DEFAULT_PROFILES_FILE", "/etc/mine.xml")
    with pytest.raises(SystemExit):
        ri.run_node(lambda: pytest.fail("no node without rclpy.init"))
    assert init_sees == {"FASTRTPS_DEFAULT_PROFILES_FILE": "/etc/mine.xml", "FASTDDS_DEFAULT_PROFILES_FILE": None}
