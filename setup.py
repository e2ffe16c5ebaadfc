"""ament_python build of gpcleg_ros (colcon build, then ros2 run gpcleg_ros <node>)."""

from glob import glob

from setuptools import find_packages, setup

PACKAGE = "gpcleg_ros"

# One console script per executable; `ros2 run` finds them under lib/gpcleg_ros.
EXECUTABLES = {
    "leg_plant": "gpcleg_ros.nodes.leg_plant:main",
    "gait_reference": "gpcleg_ros.nodes.gait_reference:main",
    "identifier": "gpcleg_ros.nodes.identifier:main",
    "model_adapter": "gpcleg_ros.nodes.model_adapter:main",
    "gpc_controller": "gpcleg_ros.nodes.gpc_controller:main",
    "pid_controller": "gpcleg_ros.nodes.pid_controller:main",
    "bag_recorder": "gpcleg_ros.nodes.bag_recorder:main",
    "composed": "gpcleg_ros.nodes.composed:main",
    "experiment": "gpcleg_ros.experiment:main",
    "analyze": "gpcleg_ros.analyze:main",
    "study": "gpcleg_ros.study:main",
}

setup(
    name=PACKAGE,
    version="0.1.0",
    packages=find_packages(exclude=["test", "test.*", "bench"]),
    package_data={PACKAGE: ["data/*.csv", "data/*.md"]},
    data_files=[
        ("share/ament_index/resource_index/packages", [f"resource/{PACKAGE}"]),
        (f"share/{PACKAGE}", ["package.xml"]),
        (f"share/{PACKAGE}/config", glob("config/*.yaml")),
    ],
    install_requires=["setuptools", "numpy", "scipy", "rosbags", "mcap", "ruamel.yaml", "pyyaml",
                      "matplotlib"],
    # `pip install .[cluster]`: the population study on a dask.distributed cluster
    # (study --scheduler); the local --workers need nothing more.
    extras_require={"cluster": ["dask[distributed]>=2024.1"], "fast": ["numba>=0.60"]},
    zip_safe=False,
    maintainer="gpcleg_ros developers",
    maintainer_email="gpcleg-ros@example.com",
    description="Emulated powered prosthetic leg with GPC+I and PID joint controllers (ROS 2 Jazzy).",
    license="Apache-2.0",
    entry_points={"console_scripts": [f"{k} = {v}" for k, v in EXECUTABLES.items()]},
)
