"""ament_python package bevdiffloc_ros: the bevdiffloc_core library plus the ROS 2 layer.

`colcon build` installs every executable into lib/bevdiffloc_ros/ (see setup.cfg), which is
where `ros2 run bevdiffloc_ros NAME` looks; `pip install -e .` puts the same commands in the
virtual environment's bin/.
"""

from glob import glob

from setuptools import find_packages, setup

PACKAGE = "bevdiffloc_ros"

# name -> module:function. The ROS-graph executables live in bevdiffloc_ros, the rest in the core.
EXECUTABLES = {
    "localizer": "bevdiffloc_ros.localizer:main",
    "replay": "bevdiffloc_ros.replay:main",
    "live_demo": "bevdiffloc_ros.demo:main",
    "convert_oxford": "bevdiffloc_core.cli.convert_oxford:main",
    "convert_nclt": "bevdiffloc_core.cli.convert_nclt:main",
    "convert_kitti": "bevdiffloc_core.cli.convert_kitti:main",
    "robot_to_bag": "bevdiffloc_core.cli.robot_to_bag:main",
    "make_benchmark": "bevdiffloc_core.cli.make_benchmark:main",
    "view_bags": "bevdiffloc_core.cli.view_bags:main",
    "train": "bevdiffloc_core.cli.train:main",
    "evaluate": "bevdiffloc_core.cli.evaluate:main",
    "bag_to_poses": "bevdiffloc_core.cli.bag_to_poses:main",
    "build_map": "bevdiffloc_core.cli.build_map:main",
    "compact_checkpoint": "bevdiffloc_core.cli.compact_checkpoint:main",
}

setup(
    name=PACKAGE,
    version="0.1.0",
    packages=find_packages(
        include=["bevdiffloc_core", "bevdiffloc_core.*", "bevdiffloc_ros", "bevdiffloc_ros.*"]
    ),
    package_data={"bevdiffloc_core": ["models/*.pt", "models/*.json", "models/*.map.npz"],
                  "bevdiffloc_ros": ["config/*"]},
    data_files=[
        ("share/ament_index/resource_index/packages", [f"resource/{PACKAGE}"]),
        (f"share/{PACKAGE}", ["package.xml"]),
        (f"share/{PACKAGE}/config", glob("config/*")),
        (f"share/{PACKAGE}/launch", glob("launch/*.launch.py")),
        (f"share/{PACKAGE}/rviz", glob("rviz/*.rviz")),
    ],
    install_requires=["setuptools"],
    zip_safe=False,
    maintainer="bevdiffloc maintainers",
    maintainer_email="maintainers@bevdiffloc.dev",
    description="BEVDiffLoc LiDAR global localization for ROS 2 Jazzy",
    license="MIT",
    python_requires=">=3.10",
    entry_points={"console_scripts": [f"{name} = {target}" for name, target in EXECUTABLES.items()]},
)
