"""ament_python package direg_ros: the ROS 2 nodes (direg_ros), the ROS-free core (direg_core)."""

from glob import glob

from setuptools import find_packages, setup

package_name = "direg_ros"

setup(
    name=package_name,
    version="0.1.0",
    packages=find_packages(include=["direg_core", "direg_core.*", "direg_ros", "direg_ros.*"]),
    data_files=[
        ("share/ament_index/resource_index/packages", ["resource/" + package_name]),
        ("share/" + package_name, ["package.xml"]),
        ("share/" + package_name + "/config", glob("config/*.yaml")),
        ("share/" + package_name + "/launch", glob("launch/*.py")),
    ],
    install_requires=["setuptools"],
    # the registration libraries `direg eval --method` compares against (evaluation/peers.py)
    # mapping: `direg align`'s pose-graph optimiser (direg_core/mapping/optimize.py)
    extras_require={
        "peers": ["kiss-matcher>=1.0", "small-gicp>=1.0"],
        "mapping": ["gtsam>=4.2"],
    },
    zip_safe=False,
    maintainer="direg developers",
    maintainer_email="direg@example.com",
    description="Unsupervised point-cloud registration by self-distillation (DiReg) for ROS 2.",
    license="Apache-2.0",
    tests_require=["pytest"],
    entry_points={
        "console_scripts": [
            "direg = direg_core.cli:main",
            "register_node = direg_ros.register_node:main",
            "trainer_node = direg_ros.trainer_node:main",
            "play = direg_ros.play:main",
        ],
    },
)
