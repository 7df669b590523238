"""ament_python package setup for dbicp_ros.

`colcon build` installs the executables into lib/dbicp_ros (see setup.cfg) so that
`ros2 run dbicp_ros covariance_node` finds them; `pip install -e .` puts the same entry
points into the virtual environment's bin/. The Python dependencies are the files in
requirements/ (node, replay, fusion, sim, train, test), offered as extras: `pip install
'.[replay]'`; in a ROS workspace the node's come from package.xml through rosdep.
"""
from glob import glob
from pathlib import Path

from setuptools import find_packages, setup

PACKAGE = "dbicp_ros"
REQUIREMENTS = Path(__file__).resolve().parent / "requirements"


def requirements(name: str) -> list[str]:
    """The requirement lines of requirements/NAME.txt, following its `-r` includes."""
    lines = []
    for line in (REQUIREMENTS / f"{name}.txt").read_text().splitlines():
        line = line.split("#", 1)[0].strip()
        if line.startswith("-r "):
            lines += requirements(Path(line[3:].strip()).stem)
        elif line:
            lines.append(line)
    return list(dict.fromkeys(lines))


setup(
    name=PACKAGE,
    version="0.1.0",
    packages=find_packages(exclude=["test", "test.*"]),
    data_files=[
        ("share/ament_index/resource_index/packages", [f"resource/{PACKAGE}"]),
        (f"share/{PACKAGE}", ["package.xml"]),
        (f"share/{PACKAGE}/config", [f for f in glob("config/*") if Path(f).is_file()]),
        (f"share/{PACKAGE}/config/presets", glob("config/presets/*")),
        (f"share/{PACKAGE}/launch", glob("launch/*.py")),
        (f"share/{PACKAGE}/models", glob("models/*.*")),
    ],
    install_requires=["setuptools"],
    extras_require={name: requirements(name) for name in ("node", "replay", "fusion", "sim", "train", "test")},
    zip_safe=False,
    maintainer="dbicp_ros maintainers",
    maintainer_email="dbicp-ros@example.org",
    description="LiDAR odometry with learned and analytic ICP covariances for ROS 2.",
    license="Apache-2.0",
    entry_points={
        "console_scripts": [
            "covariance_node = dbicp_ros.ros.node:entry_point",
            "dbicp = dbicp_ros.cli:main",
        ],
    },
)
