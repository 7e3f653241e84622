"""ament_python package ``birotor_sim``: see its package.xml and ros_pkgs/README.md."""

from setuptools import setup

PACKAGE = "birotor_sim"

setup(
    name=PACKAGE,
    version="0.1.0",
    packages=[PACKAGE],
    data_files=[
        ("share/ament_index/resource_index/packages", [f"resource/{PACKAGE}"]),
        (f"share/{PACKAGE}", ["package.xml"]),
    ],
    install_requires=["setuptools"],
    zip_safe=True,
    maintainer="birotor maintainers",
    maintainer_email="birotor@example.com",
    description="Planar bi-rotor simulator node (pymunk physics, motor lag) as a ROS 2 package.",
    license="Apache-2.0",
    entry_points={
        "console_scripts": [
            "sim_node = birotor_sim.sim_node:main",
        ],
    },
)
