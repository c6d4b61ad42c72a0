from glob import glob

from setuptools import find_packages, setup

package_name = "fastadapt_ros"

setup(
    name=package_name,
    version="0.1.0",
    packages=find_packages(include=["fastadapt_ros", "sim_bridge", "training", "training.*"]),
    data_files=[
        ("share/ament_index/resource_index/packages", [f"resource/{package_name}"]),
        (f"share/{package_name}", ["package.xml"]),
        (f"share/{package_name}/checkpoints", glob("checkpoints/*.safetensors")),
        (f"share/{package_name}/config", glob("config/*.xml")),
    ],
    install_requires=["setuptools"],
    zip_safe=True,
    maintainer="fastadapt_ros maintainers",
    maintainer_email="maintainers@fastadapt-ros.dev",
    description="Meta-train fast-adapting agents and run them on ROS 2.",
    license="Apache-2.0",
    entry_points={
        "console_scripts": [
            "policy_node = fastadapt_ros.policy_node:main",
            "sim_node = sim_bridge.sim_node:main",
            "partner_node = sim_bridge.partner_node:main",
            "make_checkpoint = fastadapt_ros.make_checkpoint:main",
            "recorder_node = fastadapt_ros.recorder_node:main",
            "replay = fastadapt_ros.replay:main",
            "recording_report = fastadapt_ros.recording_report:main",
        ],
    },
)
