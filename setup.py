"""ament_python package setup for dbicp_ros.

`colcon build` installs the executables into lib/dbicp_ros (see setup.cfg) so that
`ros2 run dbicp_ros covariance_node` finds them; `pip install -e .` puts the same entry
points into the virtual environment's bin/.
"""
from glob import glob

from setuptools import find_packages, setup

PACKAGE = "dbicp_ros"

setup(
    name=PACKAGE,
    version="0.1.0",
    packages=find_packages(exclude=["test", "test.*"]),
    data_files=[
        ("share/ament_index/resource_index/packages", [f"resource/{PACKAGE}"]),
        (f"share/{PACKAGE}", ["package.xml"]),
        (f"share/{PACKAGE}/config", glob("config/*")),
        (f"share/{PACKAGE}/launch", glob("launch/*.py")),
        (f"share/{PACKAGE}/models", glob("models/*.*")),
    ],
    install_requires=["setuptools"],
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
